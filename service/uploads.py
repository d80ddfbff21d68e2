"""Streaming ``multipart/form-data`` parsing with a size cap, straight to staging files.

FastAPI's ``UploadFile`` reads the whole request before the route runs, with no limit. Here
the body is parsed as it arrives: every file part is written to its own file in a staging
folder while its SHA-256 and size are computed, and the request is refused as soon as the
file bytes exceed the limit (or at once when ``Content-Length`` already says so), without
reading the rest. Text fields are kept in memory, capped at :data:`MAX_FIELD_BYTES` each.

Every upload route (datasets, HF request results) parses with :func:`parse_upload`, checks
the parts with :meth:`ParsedUpload.check_parts` and names the client's files, never the
staging paths, in its messages (:meth:`ParsedUpload.redact`).
"""
from __future__ import annotations

import hashlib
import os
import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Optional

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

__all__ = [
    "multipart_files_body",
    "MAX_FIELD_BYTES",
    "MAX_FILES",
    "MAX_FIELDS",
    "MULTIPART_OVERHEAD",
    "UploadError",
    "UploadTooLarge",
    "StagedFile",
    "ParsedUpload",
    "parse_upload",
    "human_size",
    "display_name",
]

#: Bytes allowed in one text field.
MAX_FIELD_BYTES = 64 * 1024
#: Files allowed in one request.
MAX_FILES = 100
#: Text fields allowed in one request.
MAX_FIELDS = 100
#: Allowance for part headers and boundaries when checking ``Content-Length`` up front.
MULTIPART_OVERHEAD = 1024 * 1024


class UploadError(Exception):
    """The request is not an acceptable upload; ``status_code`` and ``detail`` are the answer."""

    def __init__(self, detail: str, status_code: int = 422):
        super().__init__(detail)
        self.detail = detail
        self.status_code = status_code


def human_size(n: int) -> str:
    """``200000000`` -> ``"200 MB"``; sizes that are not whole kB/MB/GB stay in bytes."""
    for unit, factor in (("GB", 10**9), ("MB", 10**6), ("kB", 10**3)):
        if n >= factor and n % factor == 0:
            return f"{n // factor} {unit}"
    return f"{n} bytes"


class UploadTooLarge(UploadError):
    """The files of one request exceed the configured limit (HTTP 413)."""

    def __init__(self, limit: int):
        super().__init__(
            f"Upload too large: the files of one request may total at most {human_size(limit)} "
            f"(DFSM_MAX_UPLOAD_BYTES={limit})",
            status_code=413,
        )
        self.limit = limit


@dataclass
class StagedFile:
    """One file part written to the staging folder."""

    field_name: str
    #: The client's file name reduced to a safe base name (what messages show).
    filename: str
    path: Path
    size: int = 0
    sha256: str = ""


@dataclass
class ParsedUpload:
    files: list[StagedFile] = field(default_factory=list)
    fields: dict[str, list[str]] = field(default_factory=dict)

    def check_parts(self, file_field: str = "files", text_fields: tuple[str, ...] = ()) -> list[StagedFile]:
        """The file parts, after checking the form: files only in ``file_field``, at least one,
        no text field but ``text_fields``.

        Raises
        ------
        UploadError
            (422) naming the offending field.
        """
        unknown = sorted(set(self.fields) - set(text_fields))
        if unknown:
            names = [f"{file_field!r} (files)"] + [repr(t) for t in text_fields]
            expected = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
            raise UploadError(f"unknown form field {unknown[0]!r}; expected {expected}")
        wrong = [f.field_name for f in self.files if f.field_name != file_field]
        if wrong:
            raise UploadError(f"file part in field {wrong[0]!r}; send the files in the field {file_field!r}")
        if not self.files:
            raise UploadError(f"no file uploaded: send one or more files in the multipart field {file_field!r}")
        return list(self.files)

    def redact(self, message: str) -> str:
        """``message`` with every staging path replaced by the client's file name."""
        for f in self.files:
            message = message.replace(str(f.path), f.filename)
        return message


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def display_name(raw: str, index: int) -> str:
    """The base name of a client-side path, without control characters (max 255 chars)."""
    name = raw.replace("\\", "/").rsplit("/", 1)[-1]
    name = "".join(ch for ch in unicodedata.normalize("NFC", name) if unicodedata.category(ch)[0] != "C").strip()
    if name in ("", ".", ".."):
        name = f"upload-{index}"
    if len(name) > 255:
        stem, ext = os.path.splitext(name)
        name = stem[: 255 - len(ext)] + ext
    return name


def _disk_name(name: str) -> str:
    stem, ext = os.path.splitext(name)
    return (_UNSAFE.sub("_", stem)[:100] or "upload") + _UNSAFE.sub("_", ext)[:16]


class _Collector:
    def __init__(self, folder: Path, limit: int):
        self.folder = folder
        self.limit = limit
        self.result = ParsedUpload()
        self.total = 0
        self.n_fields = 0
        self._hname = b""
        self._hvalue = b""
        self._disposition = b""
        self._field: Optional[str] = None
        self._file: Optional[StagedFile] = None
        self._fh: Optional[BinaryIO] = None
        self._hash = None
        self._text = bytearray()
        self.error: Optional[UploadError] = None

    # python-multipart callbacks --------------------------------------------------
    def on_part_begin(self) -> None:
        self._disposition = b""
        self._field, self._file, self._fh, self._hash = None, None, None, None
        self._text = bytearray()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        if self._hname.strip().lower() == b"content-disposition":
            self._disposition = self._hvalue
        self._hname, self._hvalue = b"", b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._disposition)
        name = options.get(b"name")
        if name is None:
            raise UploadError("a multipart part has no field name (Content-Disposition name=...)")
        self._field = name.decode("utf-8", "replace")
        if b"filename" in options:
            index = len(self.result.files)
            if index >= MAX_FILES:
                raise UploadError(f"too many files in one upload: at most {MAX_FILES}")
            filename = display_name(options[b"filename"].decode("utf-8", "replace"), index)
            sub = self.folder / str(index)
            sub.mkdir()
            path = sub / _disk_name(filename)
            self._file = StagedFile(field_name=self._field, filename=filename, path=path)
            self._fh = open(path, "wb")
            self._hash = hashlib.sha256()
        else:
            self.n_fields += 1
            if self.n_fields > MAX_FIELDS:
                raise UploadError(f"too many form fields in one upload: at most {MAX_FIELDS}")

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._fh is not None:
            self.total += len(chunk)
            if self.total > self.limit:
                raise UploadTooLarge(self.limit)
            self._fh.write(chunk)
            self._hash.update(chunk)
            self._file.size += len(chunk)
        else:
            if len(self._text) + len(chunk) > MAX_FIELD_BYTES:
                raise UploadError(f"form field {self._field!r} is longer than {MAX_FIELD_BYTES} bytes")
            self._text.extend(chunk)

    def on_part_end(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._file.sha256 = self._hash.hexdigest()
            self.result.files.append(self._file)
            self._fh = None
        elif self._field is not None:
            self.result.fields.setdefault(self._field, []).append(self._text.decode("utf-8", "replace"))

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


async def parse_upload(request: Request, folder: Path, limit: int) -> ParsedUpload:
    """Parse a ``multipart/form-data`` request into staged files and text fields.

    Parameters
    ----------
    request : starlette.requests.Request
        The incoming request; its body is consumed.
    folder : Path
        An empty private staging folder; files land in ``folder/<index>/<safe name>``.
    limit : int
        Maximum total number of file bytes [bytes].

    Raises
    ------
    UploadTooLarge
        ``Content-Length`` or the streamed file bytes exceed ``limit`` (HTTP 413).
    UploadError
        Not multipart, malformed body, too many files, or an oversized text field
        (``status_code`` 415 or 422).
    """
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise UploadError("expected a multipart/form-data upload with one or more file parts named 'files'",
                          status_code=415)
    boundary = params.get(b"boundary")
    if not boundary:
        raise UploadError("the multipart/form-data upload has no boundary parameter")
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + MULTIPART_OVERHEAD:
        raise UploadTooLarge(limit)
    collector = _Collector(folder, limit)
    callbacks = {name: getattr(collector, name) for name in (
        "on_part_begin", "on_header_field", "on_header_value", "on_header_end", "on_headers_finished",
        "on_part_data", "on_part_end")}
    parser = MultipartParser(boundary, callbacks)
    try:
        async for chunk in request.stream():
            parser.write(chunk)
        parser.finalize()
        if collector._fh is not None:
            raise UploadError("the multipart/form-data body ended inside a file part (incomplete upload)")
    except FormParserError as exc:
        raise UploadError(f"malformed multipart/form-data body ({exc})") from None
    finally:
        collector.close()
    return collector.result


def multipart_files_body(field: str, description: str, **properties: dict) -> dict:
    """OpenAPI ``openapi_extra`` of a route that reads a streamed multipart upload itself:
    a required array of files ``field`` and the optional text ``properties``."""
    files = {"type": "array", "items": {"type": "string", "format": "binary"}, "description": description}
    schema = {"type": "object", "required": [field], "properties": {field: files, **properties}}
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": schema}}}}
