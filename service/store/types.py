"""Column types that behave the same on SQLite and PostgreSQL.

Non-finite numbers (NaN, +inf, -inf) are stored explicitly, never dropped or turned into
NULL, and read back as the same Python floats on both databases:

- :class:`Real` (scalar float columns, ``DOUBLE PRECISION``): PostgreSQL stores NaN and
  +/-inf natively. SQLite stores +/-inf natively but would silently turn NaN into NULL, so on
  SQLite NaN is written as the text ``'NaN'`` into the same column (SQLite keeps a text value
  in a REAL column as text); reading gives ``float('nan')`` again. NULL stays "no value".
  Ordering agrees on both: NaN sorts after every number.
- :class:`JSONValue` (JSON documents; ``JSONB`` on PostgreSQL, ``JSON`` on SQLite): strict
  JSON has no NaN/inf (PostgreSQL rejects the tokens), so every non-finite float anywhere in
  the document is encoded as the one-key object ``{"$float": "nan"}``, ``{"$float": "inf"}``
  or ``{"$float": "-inf"}`` and decoded back on read. An object of exactly that shape is
  therefore reserved. NumPy scalars and arrays are converted to plain lists and numbers on
  write. Python ``None`` for the whole value is SQL NULL.
- :class:`UTCDateTime` (``TIMESTAMP WITH TIME ZONE``): always returns timezone-aware UTC
  datetimes (SQLite has no time zones; its values are stored as UTC text).

:func:`utcnow` is the database clock as a SQL expression: ``now()`` on PostgreSQL and
``strftime('%Y-%m-%d %H:%M:%f000', 'now')`` on SQLite (millisecond resolution, the same text
format SQLAlchemy stores). Heartbeats, claims and finish times use it, never the clock of
the machine running the Python code.
"""
from __future__ import annotations

import datetime as _dt
import math
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.sql.functions import FunctionElement

__all__ = ["Real", "JSONValue", "UTCDateTime", "utcnow", "encode_json", "decode_json", "FLOAT_TAG"]

#: Key of the one-key object that encodes a non-finite float inside JSON documents.
FLOAT_TAG = "$float"
_ENCODE = {"nan": {FLOAT_TAG: "nan"}, "inf": {FLOAT_TAG: "inf"}, "-inf": {FLOAT_TAG: "-inf"}}
_DECODE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _encode_float(v: float) -> Any:
    if math.isnan(v):
        return dict(_ENCODE["nan"])
    if math.isinf(v):
        return dict(_ENCODE["inf" if v > 0 else "-inf"])
    return float(v)


def encode_json(value: Any) -> Any:
    """Return ``value`` as plain JSON-compatible data with non-finite floats tagged.

    Dict keys must be strings (other keys raise ``TypeError``); tuples become lists; NumPy
    scalars and arrays become numbers and lists.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return _encode_float(value)
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"JSON object keys must be strings; got {k!r}")
            out[k] = encode_json(v)
        return out
    if isinstance(value, (list, tuple)):
        return [encode_json(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalar or array, without importing numpy
    if callable(tolist):
        return encode_json(tolist())
    raise TypeError(f"cannot store a value of type {type(value).__name__} in a JSON column")


def decode_json(value: Any) -> Any:
    """Inverse of :func:`encode_json`: tagged objects become ``nan``/``inf``/``-inf`` floats."""
    if isinstance(value, dict):
        if len(value) == 1 and FLOAT_TAG in value and value[FLOAT_TAG] in _DECODE:
            return _DECODE[value[FLOAT_TAG]]
        return {k: decode_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode_json(v) for v in value]
    return value


class JSONValue(sa.types.TypeDecorator):
    """A JSON document (JSONB on PostgreSQL) that round-trips NaN and +/-inf (module docstring)."""

    impl = sa.JSON(none_as_null=True)
    cache_ok = True

    def load_dialect_impl(self, dialect):
        if dialect.name == "postgresql":
            return dialect.type_descriptor(postgresql.JSONB(none_as_null=True))
        return dialect.type_descriptor(sa.JSON(none_as_null=True))

    def process_bind_param(self, value, dialect):
        return None if value is None else encode_json(value)

    def process_result_value(self, value, dialect):
        return None if value is None else decode_json(value)


class _SQLiteDouble(sa.Double):
    """DOUBLE without the driver-level float() conversions, which would turn 'NaN' back into
    a float NaN that SQLite then stores as NULL."""

    def bind_processor(self, dialect):
        return None

    def result_processor(self, dialect, coltype):
        return None


class Real(sa.types.TypeDecorator):
    """A double-precision float that stores NaN and +/-inf on both databases (module docstring)."""

    impl = sa.Double()
    cache_ok = True

    def load_dialect_impl(self, dialect):
        if dialect.name == "sqlite":
            return _SQLiteDouble()
        return dialect.type_descriptor(sa.Double())

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        value = float(value)
        if math.isnan(value) and dialect.name == "sqlite":
            return "NaN"
        return value

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return float(value)  # float('NaN') for SQLite's text


class UTCDateTime(sa.types.TypeDecorator):
    """``TIMESTAMP WITH TIME ZONE`` that always gives aware UTC datetimes; naive input is UTC."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=_dt.timezone.utc)
        value = value.astimezone(_dt.timezone.utc)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=_dt.timezone.utc)
        return value.astimezone(_dt.timezone.utc)


class utcnow(FunctionElement):
    """The database clock (UTC) as a SQL expression; see the module docstring."""

    type = UTCDateTime()
    inherit_cache = True
    name = "utcnow"


@compiles(utcnow)
def _utcnow_default(element, compiler, **kw):  # pragma: no cover - other databases
    return "CURRENT_TIMESTAMP"


@compiles(utcnow, "postgresql")
def _utcnow_postgresql(element, compiler, **kw):
    return "now()"


@compiles(utcnow, "sqlite")
def _utcnow_sqlite(element, compiler, **kw):
    return "strftime('%Y-%m-%d %H:%M:%f000', 'now')"
