"""The codec round-trips every message and fails only with DecodeError."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas import MESSAGES, ControlCommand, DecodeError, SensorFrame, decode, encode
from schemas.base import Message
from services.eval.bench import sample_sensor_frame
from tests.strategies import models

FAST = settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))


@pytest.mark.parametrize("model", MESSAGES, ids=lambda m: m.SCHEMA)
def test_every_message_round_trips(model: type[Message]) -> None:
    @FAST
    @given(models(model))
    def check(message: Message) -> None:
        payload = encode(message)
        again = decode(payload, model)
        assert again == message
        assert encode(again) == payload

    check()


@pytest.mark.parametrize("model", MESSAGES, ids=lambda m: m.SCHEMA)
def test_arbitrary_bytes_raise_only_decode_error(model: type[Message]) -> None:
    @FAST
    @given(st.binary(max_size=256))
    def check(data: bytes) -> None:
        with contextlib.suppress(DecodeError):
            decode(data, model)

    check()


_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@pytest.mark.parametrize("model", MESSAGES, ids=lambda m: m.SCHEMA)
def test_hostile_maps_raise_only_decode_error(model: type[Message]) -> None:
    """Well-formed msgpack with the right schema name but junk fields."""
    keys = st.sampled_from([*model.model_fields, "extra"])

    @FAST
    @given(st.dictionaries(keys, _VALUES, max_size=6))
    def check(body: dict[str, object]) -> None:
        body = {**body, "schema": model.SCHEMA, "v": model.VERSION}
        with contextlib.suppress(DecodeError):
            decode(msgpack.packb(body, use_bin_type=True), model)

    check()


def _command() -> ControlCommand:
    return ControlCommand(tick=3, sim_time_s=0.15, steer=0.1, throttle=0.4, brake=0.0)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b"\xc1", "not msgpack"),
        (lambda b: msgpack.packb([1, 2]), "not a map"),
        (lambda b: {**b, "schema": "Plan"}, "schema is 'Plan'"),
        (lambda b: {**b, "v": 99}, "version 99 is not supported"),
        (lambda b: {k: v for k, v in b.items() if k != "v"}, "version None"),
        (lambda b: {**b, "steer": 3.0}, "steer"),
        (lambda b: {**b, "tick": "3"}, "tick"),
        (lambda b: {**b, "surprise": 1}, "surprise"),
        (lambda b: {**b, "steer": float("nan")}, "steer"),
    ],
)
def test_decode_errors_say_why(mutate, reason: str) -> None:
    body = msgpack.unpackb(encode(_command()))
    out = mutate(body)
    payload = out if isinstance(out, bytes) else msgpack.packb(out)
    with pytest.raises(DecodeError, match=reason):
        decode(payload, ControlCommand)


def test_arrays_decode_without_copy_and_read_only() -> None:
    frame = sensor_frame()
    payload = encode(frame)
    again = decode(payload, SensorFrame)
    assert again.lidar_bev.dtype == np.uint8 and again.lidar_bev.shape == (3, 128, 128)
    assert not again.lidar_bev.flags.writeable  # a view of the payload bytes
    assert not again.lidar_bev.flags.owndata
    np.testing.assert_array_equal(again.camera_front, frame.camera_front)


def test_array_length_and_dtype_are_checked() -> None:
    body = msgpack.unpackb(encode(sensor_frame()), raw=False)
    body["camera_left"]["data"] = body["camera_left"]["data"][:-4]
    with pytest.raises(DecodeError, match="camera_left"):
        decode(msgpack.packb(body, use_bin_type=True), SensorFrame)
    body = msgpack.unpackb(encode(sensor_frame()), raw=False)
    body["lidar_bev"]["dtype"] = "<f4"
    with pytest.raises(DecodeError, match="lidar_bev"):
        decode(msgpack.packb(body, use_bin_type=True), SensorFrame)


def test_wrong_dtype_is_refused_at_construction() -> None:
    with pytest.raises(ValueError, match="dtype"):
        sensor_frame(camera_front=np.zeros((128, 4), np.float64))


sensor_frame = sample_sensor_frame


def test_sensor_frame_travels_as_its_array_bytes_plus_a_small_header() -> None:
    """What keeps the figure `lead bench` reports low: arrays go as raw bytes,
    never element by element, and come back equal."""
    from services.eval.bench import _codec_us

    frame = sensor_frame()
    payload = encode(frame)
    arrays = [v for v in frame.__dict__.values() if isinstance(v, np.ndarray)]
    raw_bytes = sum(a.nbytes for a in arrays)
    assert raw_bytes > 50_000
    assert raw_bytes <= len(payload) <= raw_bytes + 1024
    assert decode(payload, SensorFrame) == frame
    per_round_trip_us = _codec_us(20)
    assert math.isfinite(per_round_trip_us)
    print(f"SensorFrame encode+decode: {per_round_trip_us:.0f} us")
