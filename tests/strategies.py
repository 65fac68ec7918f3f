"""Hypothesis strategies that build any message model from its field types."""

from __future__ import annotations

import enum
import types
import typing
from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from schemas.ndarray import NDArraySpec

_SCALARS = st.one_of(
    st.integers(-(2**31), 2**31),
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.text(max_size=12),
    st.booleans(),
)


def _bounds(metadata: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in metadata:
        for name in ("ge", "gt", "le", "lt", "min_length", "max_length", "pattern"):
            value = getattr(item, name, None)
            if value is not None:
                out[name] = value
    return out


def _number(kind: type, b: dict[str, Any]) -> st.SearchStrategy[Any]:
    if kind is int:
        lo = b.get("ge", b["gt"] + 1 if "gt" in b else -(2**31))
        hi = b.get("le", b["lt"] - 1 if "lt" in b else 2**31)
        return st.integers(lo, hi)
    lo = b.get("ge", b.get("gt"))
    hi = b.get("le", b.get("lt"))
    return st.floats(
        min_value=lo,
        max_value=hi,
        exclude_min="gt" in b,
        exclude_max="lt" in b,
        allow_nan=False,
        allow_infinity=False,
    )


def _array(spec: NDArraySpec) -> st.SearchStrategy[np.ndarray]:
    if spec.shape is None:
        shape = hnp.array_shapes(min_dims=1, max_dims=3, max_side=4)
    else:
        shape = st.tuples(
            *[st.just(n) if n is not None else st.integers(0, 5) for n in spec.shape]
        )
    elements = None
    if spec.dtype.kind == "f":
        elements = st.floats(
            allow_nan=False, allow_infinity=False, width=spec.dtype.itemsize * 8
        )
    return hnp.arrays(spec.dtype, shape, elements=elements)


def for_type(tp: Any, metadata: list[Any] | None = None) -> st.SearchStrategy[Any]:
    """A strategy for a field annotation (with its constraint metadata)."""
    metadata = list(metadata or [])
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(tp)
        return for_type(base, metadata + list(extra))
    for item in metadata:
        if isinstance(item, NDArraySpec):
            return _array(item)
    b = _bounds(metadata)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*[for_type(a, metadata) for a in typing.get_args(tp)])
    if tp is type(None):
        return st.none()
    if tp is Any:
        return _SCALARS
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return models(tp)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return st.sampled_from(list(tp))
    if tp is bool:
        return st.booleans()
    if tp in (int, float):
        return _number(tp, b)
    if tp is str:
        if "pattern" in b:
            return st.from_regex(b["pattern"], fullmatch=True).filter(
                lambda s: len(s) <= b.get("max_length", 10**9)
            )
        return st.text(
            min_size=b.get("min_length", 0), max_size=b.get("max_length", 16)
        )
    if origin is list:
        (item,) = typing.get_args(tp)
        return st.lists(
            for_type(item),
            min_size=b.get("min_length", 0),
            max_size=min(b.get("max_length", 4), 4),
        )
    if origin is dict:
        key, value = typing.get_args(tp)
        return st.dictionaries(for_type(key), for_type(value), max_size=3)
    raise NotImplementedError(f"no strategy for {tp!r}")


def _field(info: FieldInfo) -> st.SearchStrategy[Any]:
    return for_type(info.annotation, info.metadata)


def models(cls: type[BaseModel]) -> st.SearchStrategy[BaseModel]:
    """Valid instances of ``cls`` (instances its validators refuse are skipped)."""
    fields = {name: _field(info) for name, info in cls.model_fields.items()}

    @st.composite
    def build(draw: st.DrawFn) -> BaseModel:
        values = {name: draw(strategy) for name, strategy in fields.items()}
        try:
            return cls(**values)
        except ValueError:
            from hypothesis import reject

            reject()

    return build()
