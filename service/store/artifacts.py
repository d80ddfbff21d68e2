"""The artifact folder: uploaded runs, model files and HF bundles, content-addressed.

Layout under the root (``DFSM_ARTIFACT_DIR``)::

    datasets/ab/abcdef...0123.outb     uploaded runs: <kind>/<sha256[:2]>/<sha256><ext>
    hf_outputs/..., hf_requests/...    OpenFAST outputs of HF evaluations, HF request bundles
    .staging/tmpXXXX/                  uploads in progress (same file system: moves are atomic)

The database stores paths *relative to the root*, so the folder can be moved or mounted
elsewhere. A stored file is never rewritten: the same bytes always land at the same name,
and a second upload of a file reuses it.
"""
from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["ArtifactStore", "ArtifactPathError"]

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_KIND = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
_EXT = re.compile(r"^(\.[A-Za-z0-9]{1,10})*$")


class ArtifactPathError(ValueError):
    """A relative artifact path that would leave the artifact folder, or a malformed name."""


class ArtifactStore:
    """Content-addressed files under one root folder.

    Parameters
    ----------
    root : path-like
        The artifact folder (created by :meth:`ensure`).
    """

    STAGING = ".staging"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).expanduser().resolve()

    def ensure(self) -> "ArtifactStore":
        """Create the root and staging folders; return self."""
        (self.root / self.STAGING).mkdir(parents=True, exist_ok=True)
        return self

    @contextmanager
    def staging(self) -> Iterator[Path]:
        """A fresh private folder for an upload in progress, removed with its content on exit."""
        self.ensure()
        folder = Path(tempfile.mkdtemp(prefix="up-", dir=self.root / self.STAGING))
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    @staticmethod
    def content_name(kind: str, sha256: str, ext: str) -> str:
        """Relative path of the content with this hash: ``<kind>/<sha[:2]>/<sha><ext>``.

        Raises
        ------
        ArtifactPathError
            ``kind`` is not a simple lowercase word, ``sha256`` not 64 hex digits, or ``ext``
            not a plain extension.
        """
        if not _KIND.match(kind) or not _HEX64.match(sha256) or not _EXT.match(ext):
            raise ArtifactPathError(f"bad artifact name parts: kind={kind!r} sha256={sha256!r} ext={ext!r}")
        return f"{kind}/{sha256[:2]}/{sha256}{ext.lower()}"

    def path(self, relpath: str) -> Path:
        """Absolute path of a stored artifact.

        Raises
        ------
        ArtifactPathError
            ``relpath`` is absolute or leaves the artifact folder.
        """
        if not relpath or os.path.isabs(relpath):
            raise ArtifactPathError(f"artifact path must be relative to the artifact folder; got {relpath!r}")
        full = (self.root / relpath).resolve()
        if full != self.root and self.root not in full.parents:
            raise ArtifactPathError(f"artifact path {relpath!r} leaves the artifact folder")
        return full

    def exists(self, relpath: str) -> bool:
        return self.path(relpath).is_file()

    def put(self, src: str | os.PathLike, relpath: str) -> bool:
        """Move ``src`` (a staged file) to ``relpath``; True if this call created the file.

        If a file is already stored there (same content, by construction of the name), it is
        kept and ``src`` is removed. Creation is atomic (hard link, else rename), so of two
        concurrent uploads of the same bytes exactly one reports that it created the file.
        """
        dest = self.path(relpath)
        dest.parent.mkdir(parents=True, exist_ok=True)
        src = Path(src)
        try:
            os.link(src, dest)
        except FileExistsError:
            src.unlink(missing_ok=True)
            return False
        except OSError as exc:  # no hard links on this file system: exclusive rename
            if exc.errno not in (errno.EPERM, errno.EXDEV, errno.EOPNOTSUPP, errno.EMLINK, errno.ENOTSUP):
                raise
            if dest.exists():
                src.unlink(missing_ok=True)
                return False
            os.replace(src, dest)
            return True
        src.unlink(missing_ok=True)
        return True

    def store_file(self, src: str | os.PathLike, kind: str, *, sha256: str | None = None,
                   move: bool = False) -> tuple[str, bool]:
        """Store the content of ``src`` under its hash: ``(relative path, created)``.

        ``src`` is copied into staging first (or moved there with ``move=True``, e.g. a
        staged upload); its extension (``.outb``, ``.zip``...) is kept.
        """
        import hashlib

        src = Path(src)
        ext = "".join(src.suffixes[-1:]).lower()
        self.ensure()
        if move and self.root / self.STAGING in src.resolve().parents:
            staged = src
        else:
            fd, tmp = tempfile.mkstemp(prefix="put-", suffix=ext, dir=self.root / self.STAGING)
            os.close(fd)
            staged = Path(tmp)
            if move:
                shutil.move(str(src), staged)
            else:
                shutil.copyfile(src, staged)
        if sha256 is None:
            h = hashlib.sha256()
            with open(staged, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
            sha256 = h.hexdigest()
        rel = self.content_name(kind, sha256, ext)
        try:
            created = self.put(staged, rel)
        finally:
            if staged != src:
                staged.unlink(missing_ok=True)
        return rel, created

    def remove(self, relpath: str) -> None:
        """Delete a stored file (missing is fine) and its now-empty shard folder."""
        full = self.path(relpath)
        full.unlink(missing_ok=True)
        try:
            full.parent.rmdir()
        except OSError:
            pass

    def files(self) -> list[Path]:
        """Every stored file (staging excluded), for checks and tests."""
        if not self.root.exists():
            return []
        staging = self.root / self.STAGING
        return sorted(p for p in self.root.rglob("*") if p.is_file() and staging not in p.parents)
