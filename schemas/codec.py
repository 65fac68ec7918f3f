"""The one msgpack codec: ``encode(model) -> bytes``, ``decode(bytes, M) -> M``.

A payload is a msgpack map of the model's fields plus ``schema`` (the
model's wire name) and ``v`` (its version). Arrays travel as raw bytes
(:mod:`schemas.ndarray`). Decoding is strict and fails with exactly one
exception type, :class:`DecodeError`, whose message says why: not
msgpack, not a map, wrong schema name, unsupported version, or which
fields failed validation.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from schemas.base import Message
from schemas.ndarray import array_to_wire

__all__ = ["DecodeError", "decode", "encode", "peek_schema"]

M = TypeVar("M", bound=Message)

MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
"""Payloads larger than this are refused before unpacking."""


class DecodeError(ValueError):
    """A payload that does not decode into the expected message."""

    def __init__(self, reason: str, *, schema: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.schema = schema


def _default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return array_to_wire(value)
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


def encode(message: Message) -> bytes:
    """Serialise a message (with its ``schema`` and ``v`` fields) to msgpack."""
    cls = type(message)
    if not cls.SCHEMA:
        raise TypeError(f"{cls.__name__} has no SCHEMA name")
    body = message.model_dump(mode="python", round_trip=True)
    body["schema"] = cls.SCHEMA
    body["v"] = cls.VERSION
    return msgpack.packb(body, use_bin_type=True, default=_default)


def _unpack(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload is {type(data).__name__}, not bytes")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} bytes exceeds the limit")
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many unrelated types
        raise DecodeError(f"not msgpack: {type(exc).__name__}: {exc}") from exc
    if not isinstance(body, dict):
        raise DecodeError(f"payload is a msgpack {type(body).__name__}, not a map")
    return body


def peek_schema(data: bytes | bytearray | memoryview) -> str:
    """The ``schema`` name a payload claims, without validating it."""
    schema = _unpack(data).get("schema")
    if not isinstance(schema, str):
        raise DecodeError("payload has no schema name")
    return schema


def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode and validate a payload as ``expected``; raise DecodeError."""
    body = _unpack(data)
    schema = body.pop("schema", None)
    version = body.pop("v", None)
    if schema != expected.SCHEMA:
        raise DecodeError(
            f"schema is {str(schema)[:64]!r}, expected {expected.SCHEMA!r}",
            schema=expected.SCHEMA,
        )
    if type(version) is not int or version != expected.VERSION:
        raise DecodeError(
            f"{expected.SCHEMA} version {repr(version)[:16]} is not supported "
            f"(this build speaks v{expected.VERSION})",
            schema=expected.SCHEMA,
        )
    try:
        return expected.model_validate(body)
    except ValidationError as exc:
        details = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '<root>'}: {err['msg']}"
            for err in exc.errors(include_url=False)[:8]
        )
        raise DecodeError(
            f"{expected.SCHEMA} fields invalid: {details}", schema=expected.SCHEMA
        ) from exc
    except Exception as exc:  # a validator tripping on hostile input
        raise DecodeError(
            f"{expected.SCHEMA} failed validation: {type(exc).__name__}",
            schema=expected.SCHEMA,
        ) from exc
