"""NumPy array fields for message models.

Arrays travel as ``{"dtype": "<f4", "shape": [3, 128], "data": <raw bytes>}``,
never as lists of numbers: packing 22 k floats as a list costs ~0.5 ms on
the reference VM against ~10 µs as bytes (``research/zenoh.md`` §4).
Decoding wraps the received bytes with :func:`numpy.frombuffer`, so the
array is a read-only view of the payload and nothing is copied.

Use :func:`NDArray` in a model::

    class Frame(Message):
        raster: NDArray("uint8", shape=(3, None, None))
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import PydanticCustomError, core_schema

__all__ = ["NDArray", "NDArraySpec", "array_to_wire"]

MAX_NDIM = 8
"""Largest number of dimensions accepted on the wire."""


class NDArraySpec:
    """Validation rules for one array field: exact dtype and optional shape.

    ``shape`` entries of ``None`` accept any size along that axis; a shape of
    ``None`` accepts any number of dimensions.
    """

    def __init__(self, dtype: str, shape: tuple[int | None, ...] | None) -> None:
        self.dtype = np.dtype(dtype)
        if self.dtype.hasobject:
            raise TypeError("object arrays cannot travel on the wire")
        self.shape = shape

    def __repr__(self) -> str:
        return f"NDArray({self.dtype.name!r}, shape={self.shape})"

    def _check_shape(self, shape: tuple[int, ...]) -> None:
        if self.shape is None:
            return
        if len(shape) != len(self.shape) or any(
            want is not None and got != want
            for got, want in zip(shape, self.shape, strict=True)
        ):
            raise PydanticCustomError(
                "ndarray_shape",
                "array shape {got} does not match {want}",
                {"got": list(shape), "want": list(self.shape)},
            )

    def validate(self, value: Any) -> np.ndarray:
        """Accept an ndarray of the exact dtype, or its wire dict."""
        if isinstance(value, np.ndarray):
            if value.dtype != self.dtype:
                raise PydanticCustomError(
                    "ndarray_dtype",
                    "array dtype {got} is not {want}",
                    {"got": value.dtype.name, "want": self.dtype.name},
                )
            self._check_shape(value.shape)
            return np.ascontiguousarray(value)
        if isinstance(value, dict):
            return self._from_wire(value)
        raise PydanticCustomError(
            "ndarray_type",
            "expected an ndarray or its wire form, got {got}",
            {"got": type(value).__name__},
        )

    def _from_wire(self, value: dict[Any, Any]) -> np.ndarray:
        if set(value) != {"dtype", "shape", "data"}:
            raise PydanticCustomError(
                "ndarray_wire", "array wire form needs exactly dtype, shape, data"
            )
        dtype, shape, data = value["dtype"], value["shape"], value["data"]
        if not isinstance(dtype, str) or dtype not in (
            self.dtype.str,
            self.dtype.name,
        ):
            raise PydanticCustomError(
                "ndarray_dtype",
                "array dtype {got} is not {want}",
                {"got": str(dtype)[:32], "want": self.dtype.str},
            )
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(type(n) is int and n >= 0 for n in shape)
        ):
            raise PydanticCustomError(
                "ndarray_wire", "array shape must be a list of non-negative ints"
            )
        if not isinstance(data, bytes | bytearray | memoryview):
            raise PydanticCustomError("ndarray_wire", "array data must be bytes")
        self._check_shape(tuple(shape))
        expected = math.prod(shape) * self.dtype.itemsize
        if len(data) != expected:
            raise PydanticCustomError(
                "ndarray_wire",
                "array data has {got} bytes, shape needs {want}",
                {"got": len(data), "want": expected},
            )
        return np.frombuffer(data, dtype=self.dtype).reshape(shape)

    def serialize(self, value: np.ndarray, info: core_schema.SerializationInfo) -> Any:
        if info.mode == "json":
            return {
                "dtype": value.dtype.str,
                "shape": list(value.shape),
                "data": value.tolist(),
            }
        return value

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                self.serialize, info_arg=True
            ),
        )

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        return {
            "type": "object",
            "description": f"ndarray dtype={self.dtype.str} shape={self.shape}",
            "properties": {
                "dtype": {"const": self.dtype.str},
                "shape": {"type": "array", "items": {"type": "integer"}},
                "data": {"type": "string", "contentEncoding": "binary"},
            },
            "required": ["dtype", "shape", "data"],
        }


def NDArray(  # noqa: N802 - reads as a type in annotations
    dtype: str, shape: tuple[int | None, ...] | None = None
) -> Any:
    """Annotated ndarray type with a fixed dtype and optional shape."""
    return Annotated[np.ndarray, NDArraySpec(dtype, shape)]


def array_to_wire(value: np.ndarray) -> dict[str, Any]:
    """The msgpack-ready wire form of an array (data as a zero-copy buffer)."""
    contiguous = np.ascontiguousarray(value)
    return {
        "dtype": contiguous.dtype.str,
        "shape": list(contiguous.shape),
        "data": memoryview(contiguous).cast("B") if contiguous.size else b"",
    }
