"""`bellabot soak`'s sampler on a real supervisor: a child killed and restarted is read by its
new pid, shows as down in between, and its restart is in the report."""

from __future__ import annotations

import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from support import wait_until

from bellabot.common.soak import Bounds, read_process, soak_report
from bellabot.services.launch.soak import Sampler
from bellabot.services.launch.supervisor import Supervisor


@dataclass(frozen=True)
class Sleeper:
    """A child that says hello (its log) and waits to be stopped."""

    name: str = "sleeper"

    def argv(self) -> list[str]:
        return [sys.executable, "-c", "import time; print('hello', flush=True); time.sleep(600)"]


def test_the_sampler_reads_a_restarted_child_by_its_new_pid(tmp_path: Path) -> None:
    supervisor = Supervisor([Sleeper()], tmp_path / "logs")
    supervisor.start()
    try:
        child = supervisor.children[0]
        sampler = Sampler(supervisor, tmp_path)
        log = tmp_path / "logs" / "sleeper.log"
        assert wait_until(lambda: log.exists() and log.read_text() == "hello\n", 10.0)
        first = sampler.sample(0)
        assert child.running is not None
        old_pid = child.running.pid
        os.kill(old_pid, signal.SIGKILL)
        # The supervisor waits a second before the first restart: the child is down meanwhile.
        assert wait_until(lambda: child.running is None, 10.0)
        down = sampler.sample(1)
        assert wait_until(
            lambda: (
                child.running is not None
                and read_process(child.running.pid) is not None
                and log.read_text() == "hello\n" * 2
            ),
            10.0,
        )
        again = sampler.sample(2)
    finally:
        supervisor.stop()
    before, between, after = (s.processes["sleeper"] for s in (first, down, again))
    assert before.pid == old_pid and before.rss_bytes and before.threads == 1
    assert before.log_bytes == len("hello\n") and before.restarts == 0
    assert between.pid is None and between.rss_bytes is None and between.restarts == 1
    assert after.pid not in (None, old_pid) and after.rss_bytes and after.restarts == 1
    assert after.log_bytes == 2 * len("hello\n")  # one log for both lives
    report = soak_report([first, down, again], 0, Bounds(log_bytes=1000, learner_state_bytes=1))
    assert report["restarts"] == {"sleeper": {"exits": 1, "new_life_at_trials": [2]}}
