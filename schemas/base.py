"""Base classes shared by every message model.

Every message is a frozen pydantic model that forbids unknown fields,
validates strictly (no silent ``"5"`` → ``5`` coercion) and rejects NaN and
infinity. Its wire name and version are class attributes, written by the
codec as the ``schema`` and ``v`` fields of each payload.
"""

from __future__ import annotations

import enum
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, GetCoreSchemaHandler
from pydantic_core import core_schema

__all__ = ["Message", "Stamped", "WireEnum", "WireIntEnum", "deep_equal"]


class WireEnum(enum.StrEnum):
    """String enum that validates from its value even in strict mode.

    msgpack carries enums as plain strings; strict pydantic would insist on
    an enum instance, so members are looked up by value instead.
    """

    @classmethod
    def __get_pydantic_core_schema__(
        cls, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.enum_schema(
            cls, list(cls.__members__.values()), sub_type="str", strict=False
        )


class WireIntEnum(enum.IntEnum):
    """Integer enum that validates from its value even in strict mode."""

    @classmethod
    def __get_pydantic_core_schema__(
        cls, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.enum_schema(
            cls, list(cls.__members__.values()), sub_type="int", strict=False
        )


def deep_equal(a: Any, b: Any) -> bool:
    """Structural equality that understands ndarrays inside containers."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and bool(np.array_equal(a, b))
        )
    if isinstance(a, BaseModel) or isinstance(b, BaseModel):
        return type(a) is type(b) and deep_equal(a.__dict__, b.__dict__)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(deep_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(
            deep_equal(x, y) for x, y in zip(a, b, strict=True)
        )
    return bool(a == b)


class Message(BaseModel):
    """A value that crosses a process boundary.

    Subclasses set ``SCHEMA`` (the wire name, unique across the registry) and
    ``VERSION`` (bumped on any incompatible change).
    """

    model_config = ConfigDict(
        frozen=True, extra="forbid", strict=True, allow_inf_nan=False
    )

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BaseModel):
            return NotImplemented
        return deep_equal(self, other)

    __hash__ = None  # type: ignore[assignment]  # arrays make models unhashable


class Stamped(Message):
    """A message stamped with the simulation clock (DESIGN §4)."""

    tick: int = Field(ge=0, description="simulation tick the message refers to")
    sim_time_s: float = Field(ge=0.0, description="simulation time of that tick [s]")
