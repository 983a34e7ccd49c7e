"""The topic table is the one place a key, its model and its QoS are stated: RigKeys, the
runtime, the laptop catalog and docs/keys.md all follow it."""

from __future__ import annotations

from pathlib import Path

import pytest

from bellabot.common.wire import topics
from bellabot.common.wire.keys import RigKeys
from bellabot.common.wire.messages import Command
from bellabot.common.wire.topics import BY_NAME, TOPICS, Congestion, Kind, render_keys_doc
from bellabot.services.laptop import catalog

REPO = Path(__file__).resolve().parents[2]


def test_docs_keys_md_is_generated_from_the_table() -> None:
    assert (REPO / "docs" / "keys.md").read_text() == render_keys_doc(), (
        "docs/keys.md is stale: python -m bellabot.common.wire.topics --write docs/keys.md"
    )


def test_each_topic_is_its_module_constant_and_every_plain_key_is_a_rigkeys_attribute() -> None:
    keys = RigKeys("x")
    for topic in TOPICS:
        assert getattr(topics, topic.name.upper()) is topic
        assert BY_NAME[topic.name] is topic
        if "{" not in topic.path:
            assert getattr(keys, topic.name) == f"bellabot/x/{topic.path}"


@pytest.mark.parametrize("topic", TOPICS, ids=[t.name for t in TOPICS])
def test_commands_block_and_streams_drop(topic: topics.Topic) -> None:
    if topic.model is not None and issubclass(topic.model, Command):
        assert topic.kind is Kind.QUERY or topic.congestion is Congestion.BLOCK
    if topic.rate.endswith("Hz") and topic.kind is Kind.PUBLISH:
        assert topic.congestion is Congestion.DROP, "a periodic stream must never block"


def test_the_laptop_catalog_is_the_table() -> None:
    keys = RigKeys("sim")
    for topic in TOPICS:
        if topic.kind is Kind.PUBLISH and topic.model is not None:
            key = topic.key("sim", service="map", host="h", stage=1)
            assert catalog.kind_of(key) is topic, key
    assert catalog.kind_of(keys.orchestrator_ctl) is None
    assert catalog.kind_of(keys.alive("neck", "h", "1.a")) is None
