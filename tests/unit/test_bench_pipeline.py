"""The latency bench's patience: a warm-up contact, the first through fresh processes, may run
cold for longer than a measured one (a suite run beside the rest of the tests once saw the first
orient command come after more than the measured contacts' 3 s, and the whole bench failed)."""

from __future__ import annotations

import pytest

from bellabot.bench.pipeline import (
    EVENT_TIMEOUT_S,
    WARMUP_CONTACTS,
    WARMUP_TIMEOUT_S,
    contact_timeout_s,
)

pytestmark = pytest.mark.unit


def test_the_warm_up_contacts_wait_longer_than_the_measured_ones() -> None:
    assert WARMUP_TIMEOUT_S >= 10.0 * EVENT_TIMEOUT_S
    assert [contact_timeout_s(index) for index in range(WARMUP_CONTACTS)] == [
        WARMUP_TIMEOUT_S
    ] * WARMUP_CONTACTS
    assert contact_timeout_s(WARMUP_CONTACTS) == EVENT_TIMEOUT_S
    assert contact_timeout_s(WARMUP_CONTACTS + 40) == EVENT_TIMEOUT_S
