"""The key registry: unique keys, a model for every key, safe templating."""

from __future__ import annotations

import pytest
import zenoh

from schemas import MESSAGES
from schemas.topics import (
    LLM_ALIVE,
    LLM_WORKER,
    SENSORS,
    TOPICS,
    Delivery,
    KeyTemplateError,
    Pattern,
)


def test_names_and_templates_are_unique() -> None:
    assert len({t.name for t in TOPICS}) == len(TOPICS)
    assert len({t.template for t in TOPICS}) == len(TOPICS)
    keys = [t.key("r1", "w1" if "id" in t.params else None) for t in TOPICS]
    assert len(set(keys)) == len(keys)


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: t.name)
def test_every_key_has_its_models(topic) -> None:
    if topic.pattern is Pattern.PUBSUB:
        assert topic.model in MESSAGES and topic.reply is None
    elif topic.pattern is Pattern.QUERYABLE:
        assert topic.model in MESSAGES and topic.reply in MESSAGES
    else:
        assert topic.model is None and "id" in topic.params


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: t.name)
def test_keys_are_valid_zenoh_key_expressions(topic) -> None:
    key = topic.key("run-1", "w.1" if "id" in topic.params else None)
    assert str(zenoh.KeyExpr(key)) == key
    assert key.startswith("lead/v1/")
    assert "*" not in key and "$" not in key


def test_run_templating_and_wildcards() -> None:
    assert SENSORS.key() == "lead/v1/default/sim/sensors"
    assert SENSORS.key("eval-3") == "lead/v1/eval-3/sim/sensors"
    assert LLM_WORKER.key(id="gpu0") == "lead/v1/llm/worker/gpu0"
    assert LLM_ALIVE.wildcard() == "lead/v1/llm/alive/*"
    assert LLM_ALIVE.id_of("lead/v1/llm/alive/gpu0") == "gpu0"


@pytest.mark.parametrize(
    "bad",
    ["", "*", "**", "a*b", "$*", "a$b", "a/b", "/", "a b", "?x", "#", "-x", "x" * 65],
)
def test_ids_that_would_break_keys_are_refused(bad: str) -> None:
    with pytest.raises(KeyTemplateError):
        SENSORS.key(bad)
    with pytest.raises(KeyTemplateError):
        LLM_WORKER.key(id=bad)


def test_id_is_required_exactly_where_the_template_has_one() -> None:
    with pytest.raises(KeyTemplateError):
        LLM_WORKER.key()
    with pytest.raises(KeyTemplateError):
        SENSORS.key(id="w1")


def test_streams_are_latest_only_and_requests_are_queued() -> None:
    by_name = {t.name: t for t in TOPICS}
    for name in ("sensors", "truth", "plan", "arbiter_state"):
        assert by_name[name].qos.delivery is Delivery.LATEST
    for name in ("control", "events", "decisions"):
        assert by_name[name].qos.delivery is Delivery.FIFO
        assert by_name[name].qos.depth >= 16
