"""What a spec may ask for: the files it may name (:class:`FileAccess`, one resolver for every
file field) and the work it may ask for (:class:`SpecLimits`)."""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

# ----------------------------------------------------------------------------- context
@dataclass(frozen=True)
class SpecLimits:
    """Bounds on the work one study may ask for (``None``: no bound).

    The service takes them from its settings (``DFSM_SPEC_MAX_LOAD_CASES``...); a spec beyond
    one is refused at submit with the field and the limit in the message."""

    max_load_cases: Optional[int] = 100
    max_seeds: Optional[int] = 20
    max_duration: Optional[float] = 3600.0
    min_dt: Optional[float] = 1e-3
    max_case_steps: Optional[int] = 200_000
    max_hf: Optional[int] = 500
    max_evals: Optional[int] = 5000
    max_iter: Optional[int] = 500
    max_variables: Optional[int] = 16
    max_designs: Optional[int] = 12
    max_stages: Optional[int] = 8

    @classmethod
    def none(cls) -> "SpecLimits":
        """No bound at all."""
        return cls(**{f.name: None for f in fields(cls)})


#: ``lookup(kind, id, field) -> Path`` of a file the team owns (``kind`` e.g. ``"model"``).
Lookup = Callable[[str, int, str], Path]


@dataclass(frozen=True)
class FileAccess:
    """How the file fields of a spec resolve (one resolver for every file field).

    Parameters
    ----------
    unrestricted : bool
        Any path the process can read (the local ``dfsm run``); relative paths against the
        spec's folder. Otherwise only paths under ``roots`` (relative names are looked up in
        each root in turn), and a path outside them is refused whether it exists or not.
    roots : tuple of Path
        The operator's allow-listed folders (``DFSM_SPEC_FILE_ROOTS``).
    lookup : callable, optional
        ``lookup(kind, id, field)``: the file of something the team owns by id (``dfsm.model_id``);
        raises ``ValueError`` (a 422 naming the field) or the service's not-found error.
    """

    unrestricted: bool = True
    roots: tuple[Path, ...] = ()
    lookup: Optional[Lookup] = None

    @classmethod
    def restricted(cls, roots: Sequence[str | os.PathLike] = (), lookup: Optional[Lookup] = None) -> "FileAccess":
        return cls(False, tuple(Path(r).expanduser().resolve() for r in roots), lookup)

    def refusal(self, value: str) -> str:
        where = (" or a path under one of the folders this server allows (DFSM_SPEC_FILE_ROOTS)" if self.roots
                 else "; this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)")
        return f"{value!r} is not a file this study may use: name a file the team owns by id (dfsm.model_id){where}"

    def resolve(self, value: Any, base_dir: Optional[Path]) -> Path:
        """The file a field names (raises ``ValueError`` with the message of the field)."""
        if not isinstance(value, (str, os.PathLike)) or not str(value).strip():
            raise ValueError(f"must be a non-empty string; got {value!r}")
        text = str(value)
        if "\x00" in text:
            raise ValueError("must not contain NUL characters")
        if self.unrestricted:
            p = Path(text).expanduser()
            if not p.is_absolute() and base_dir is not None:
                p = base_dir / p
            if not p.is_file():
                raise ValueError(f"file {str(p)!r} not found")
            return p
        p = Path(text)
        candidates = [p] if p.is_absolute() else [root / p for root in self.roots]
        for c in candidates:
            try:
                real = c.resolve()
            except (OSError, RuntimeError):
                continue
            if any(real == r or real.is_relative_to(r) for r in self.roots):
                if real.is_file():
                    return real
                if p.is_absolute():
                    raise ValueError(f"file {text!r} not found")
        if candidates and not p.is_absolute():
            inside = [c for c in candidates if _inside(c, self.roots)]
            if inside:
                raise ValueError(f"file {text!r} not found in the allowed folders")
        raise ValueError(self.refusal(text))


def _inside(p: Path, roots: Sequence[Path]) -> bool:
    try:
        real = p.resolve()
    except (OSError, RuntimeError):
        return False
    return any(real == r or real.is_relative_to(r) for r in roots)
