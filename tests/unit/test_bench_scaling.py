"""What the several-rigs bench hears of one rig: a fault counted once per pause, with its
reason, and each contact paired with its own bias and with the first STOP after it."""

from __future__ import annotations

import os
from dataclasses import dataclass

import pytest
from support import contact_on

from bellabot.bench.harness import BenchError
from bellabot.bench.scaling import CpuSampler, RigWatch
from bellabot.common.wire.codec import Message, encode
from bellabot.common.wire.messages import BiasMsg, NeckCmdMsg, NeckCommand, Phase, StateMsg

pytestmark = pytest.mark.unit


@dataclass
class Sample:
    payload: bytes


def sample(message: Message) -> Sample:
    return Sample(encode(message))


def state(phase: Phase, message: str = "") -> Sample:
    return sample(
        StateMsg(
            phase=phase,
            trial=1,
            contacts_target=8,
            contacts_done=1,
            failed_trials=0,
            message=message,
            t_ns=1,
        )
    )


def test_a_fault_is_counted_once_per_pause_with_its_reason() -> None:
    watch = RigWatch()
    silent = "the camera service fell silent (nothing heard from it for more than 0.5 s)"
    for phase, message in [
        (Phase.EXPLORE, ""),
        (Phase.FAULT, silent),
        (Phase.FAULT, silent),
        (Phase.RESET, ""),
        (Phase.FAULT, "the neck service fell silent"),
    ]:
        watch.on_state(state(phase, message))
    assert watch.faults == [silent, "the neck service fell silent"]
    assert watch.in_fault


def test_each_contact_meets_its_own_bias_and_the_first_stop_after_it() -> None:
    watch = RigWatch()
    watch.contacts = {1: (1_000_000, 2_000_000), 2: (10_000_000, 11_000_000)}
    watch.biases = {2: 13_000_000, 1: 4_000_000}
    watch.stops = [12_000_000, 3_000_000, 30_000_000]
    to_bias, to_stop = watch.latencies()
    assert to_bias == [3.0, 3.0]
    assert to_stop == [2.0, 2.0]


def test_a_contact_with_no_stop_before_the_next_contact_has_none() -> None:
    """A contact the orchestrator did not stop for is not paired with a later trial's STOP (the
    first full bench paired such contacts with STOPs seconds later)."""
    watch = RigWatch()
    watch.contacts = {1: (1_000_000, 2_000_000), 2: (10_000_000, 11_000_000)}
    watch.stops = [12_000_000]
    assert watch.latencies()[1] == [2.0]


def test_what_arrives_is_decoded_and_a_bias_kept_at_its_first_arrival() -> None:
    watch = RigWatch()
    watch.on_contact(sample(contact_on(5, 3, 4.0)))
    bias = BiasMsg(
        contact_seq=5,
        estimate_mm=[1.0, 2.0],
        bias_mm=[0.0, 0.0],
        target_mm=[1.0, 2.0],
        learner="paper",
        updates=0,
        onset_t_ns=1,
    )
    watch.on_bias(sample(bias))
    first = watch.biases[5]
    watch.on_bias(sample(bias))
    watch.on_neck(sample(NeckCmdMsg(request_id=1, command=NeckCommand.STOP)))
    watch.on_neck(sample(NeckCmdMsg(request_id=2, command=NeckCommand.ACK)))
    assert set(watch.contacts) == {5} and watch.biases[5] == first and len(watch.stops) == 1


def test_the_routers_cpu_sampler_stops_when_a_run_fails() -> None:
    """A demo that fails raises BenchError mid-run: the sampler's thread must not go on
    sampling a router that is being stopped."""
    with pytest.raises(BenchError), CpuSampler(os.getpid()) as sampler:
        raise BenchError("the demo of scale1 exited 1")
    assert not sampler.thread.is_alive()
