"""Service config loading and zenoh session settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import Field

from services.common.config import ServiceConfig, load_config
from services.common.errors import ConfigError
from services.common.zenoh_settings import DEFAULT_ROUTER_ENDPOINT, ZenohSettings


class Inner(ServiceConfig):
    gain: float = 1.5


class Example(ServiceConfig):
    wait_threshold_s: float = Field(default=8.0, gt=0)
    name: str = "a"
    inner: Inner = Inner()


def test_defaults_file_and_overrides_stack(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("wait_threshold_s: 6\ninner:\n  gain: 2.0\n")
    cfg = load_config(Example, path, ["name=b", "inner.gain=3"])
    assert (cfg.wait_threshold_s, cfg.name, cfg.inner.gain) == (6.0, "b", 3.0)
    assert load_config(Example).wait_threshold_s == 8.0
    with pytest.raises(ValueError):
        cfg.name = "c"  # frozen


@pytest.mark.parametrize(
    ("text", "overrides", "message"),
    [
        ("wait_threshold_s: -1\n", [], "wait_threshold_s"),
        ("unknown_key: 1\n", [], "unknown_key"),
        ("- a\n- b\n", [], "mapping"),
        ("a: [\n", [], "not valid YAML"),
        ("", ["inner.gain=fast"], "inner.gain"),
        ("", ["novalue"], "KEY=VALUE"),
    ],
)
def test_bad_config_names_file_and_field(
    tmp_path: Path, text: str, overrides: list[str], message: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(Example, path, overrides)
    if not overrides or "=" in overrides[0]:
        assert "bad.yaml" in str(info.value) or "KEY=VALUE" in str(info.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(Example, tmp_path / "nope.yaml")


def _values(settings: ZenohSettings, file_values: dict | None = None) -> dict:
    return {k: json.loads(v) for k, v in settings.overrides(file_values or {}).items()}


def test_peer_defaults_connect_to_the_local_router_on_loopback() -> None:
    values = _values(ZenohSettings())
    assert values["mode"] == "peer"
    assert values["connect/endpoints"] == [DEFAULT_ROUTER_ENDPOINT]
    assert values["listen/endpoints"] == ["tcp/127.0.0.1:0"]
    assert values["scouting/multicast/enabled"] is False


def test_flags_override_and_file_values_are_kept() -> None:
    from_file = {"mode": "client", "connect/endpoints": ["tls/h:7448"]}
    values = _values(ZenohSettings(), from_file)
    assert values["mode"] == "client"
    assert "connect/endpoints" not in values  # the file's endpoints stay
    values = _values(ZenohSettings(connect=["tcp/10.0.0.1:7447"]), from_file)
    assert values["connect/endpoints"] == ["tcp/10.0.0.1:7447"]


def test_multicast_is_off_even_if_a_file_enables_it(tmp_path: Path) -> None:
    from services.common.zenoh_bus import zenoh_config

    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    config = zenoh_config(ZenohSettings(config_file=path))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("path", sorted(Path("deploy/zenoh").glob("*.json5")), ids=str)
def test_shipped_zenoh_configs_parse_with_multicast_off(path: Path) -> None:
    import zenoh

    config = zenoh.Config.from_file(str(path))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("mode")) in ("router", "peer", "client")
