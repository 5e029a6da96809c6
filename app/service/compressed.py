"""Compressed columns: the rows that grow with agents x timesteps (analyses, plans, constraints, planner texts)
are stored as zlib-compressed bytes (BLOB on SQLite, BYTEA on PostgreSQL) and decoded on read.

Two forms, told apart by their first byte:

- whole: the value's compact JSON, compressed (a zlib stream, first byte 0x78);
- by member (:class:`CompressedJSON` ``by_member=True``, for the analyses, JSON objects whose parts are read
  alone): ``M``, the length of a key table (4 bytes, big-endian), the key table (JSON ``[[key, size], ...]``),
  then each member's value compressed on its own, in that order, so that :func:`json_members` decompresses only
  the members asked for.

JSON is written with orjson (compact; a NaN or an infinity, which JSON does not have, becomes null as in every
document of the API). Selecting ``stored(column)`` gives a row's bytes as stored, for :func:`json_bytes` and
:func:`json_members`.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from typing import Any

import orjson
from sqlalchemy import LargeBinary, type_coerce
from sqlalchemy.types import TypeDecorator

LEVEL = 6  # zlib's default: bench/output_size.py measures the bytes and the seconds it gives
_BY_MEMBER = b"M"
_TABLE_SIZE = struct.Struct(">I")


def _dumps(value: Any) -> bytes:
    return orjson.dumps(value, option=orjson.OPT_NON_STR_KEYS)


def encode_json(value: Any, *, by_member: bool = False) -> bytes:
    """``value`` (JSON data) compressed whole, or, an object ``by_member``, member by member."""
    if not by_member:
        return zlib.compress(_dumps(value), LEVEL)
    if not isinstance(value, dict):
        raise TypeError(f"a JSON object is stored by member, not a {type(value).__name__}")
    chunks = [zlib.compress(_dumps(member), LEVEL) for member in value.values()]
    table = _dumps([[key, len(chunk)] for key, chunk in zip(value, chunks, strict=True)])
    return b"".join([_BY_MEMBER, _TABLE_SIZE.pack(len(table)), table, *chunks])


def _member_chunks(blob: bytes) -> Iterable[tuple[str, memoryview]]:
    view = memoryview(blob)
    (size,) = _TABLE_SIZE.unpack_from(view, 1)
    start = 1 + _TABLE_SIZE.size + size
    for key, length in orjson.loads(view[1 + _TABLE_SIZE.size : start]):
        yield key, view[start : start + length]
        start += length


def _by_member(blob: bytes) -> bool:
    return blob[:1] == _BY_MEMBER


def decode_json(blob: bytes) -> Any:
    """The JSON data of a stored value, in either form."""
    if _by_member(blob):
        return {key: orjson.loads(zlib.decompress(chunk)) for key, chunk in _member_chunks(blob)}
    return orjson.loads(zlib.decompress(blob))


def json_bytes(blob: bytes) -> bytes:
    """The JSON text of a stored value, without building it in Python."""
    if not _by_member(blob):
        return zlib.decompress(blob)
    members = (_dumps(key) + b":" + zlib.decompress(chunk) for key, chunk in _member_chunks(blob))
    return b"{" + b",".join(members) + b"}"


def json_members(blob: bytes, keys: Iterable[str]) -> dict[str, Any]:
    """The members ``keys`` of a stored JSON object (those it has): only theirs are decompressed when it is
    stored by member."""
    wanted = set(keys)
    if not _by_member(blob):
        return {key: value for key, value in decode_json(blob).items() if key in wanted}
    return {key: orjson.loads(zlib.decompress(chunk)) for key, chunk in _member_chunks(blob) if key in wanted}


def member_texts(blob: bytes, keys: Iterable[str]) -> dict[str, bytes]:
    """The JSON text of the members ``keys`` of a stored JSON object (those it has), never parsed: only theirs
    are decompressed when it is stored by member."""
    wanted = set(keys)
    if not _by_member(blob):
        return {key: _dumps(value) for key, value in json_members(blob, wanted).items()}
    return {key: zlib.decompress(chunk) for key, chunk in _member_chunks(blob) if key in wanted}


def encode_text(text: str) -> bytes:
    return zlib.compress(text.encode(), LEVEL)


def decode_text(blob: bytes) -> str:
    return zlib.decompress(blob).decode()


class CompressedJSON(TypeDecorator):
    """A JSON column stored compressed; Python None is SQL NULL."""

    impl = LargeBinary
    cache_ok = True

    def __init__(self, by_member: bool = False):
        super().__init__()
        self.by_member = by_member

    def process_bind_param(self, value, dialect):
        return None if value is None else encode_json(value, by_member=self.by_member)

    def process_result_value(self, value, dialect):
        return None if value is None else decode_json(value)


class CompressedText(TypeDecorator):
    """A text column stored compressed; Python None is SQL NULL."""

    impl = LargeBinary
    cache_ok = True

    def process_bind_param(self, value, dialect):
        return None if value is None else encode_text(value)

    def process_result_value(self, value, dialect):
        return None if value is None else decode_text(value)


def stored(column):
    """``column`` as it is stored (its compressed bytes), to select instead of the decoded value."""
    return type_coerce(column, LargeBinary)
