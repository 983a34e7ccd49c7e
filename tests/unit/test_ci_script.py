""".ci/run runs exactly the README's test command: what CI judges is what a user is told to run."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).parents[2]
# The README's test command: the shell block under "Tests —".
TEST_BLOCK = re.compile(r"^Tests —.*?\n```sh\n(?P<command>.+?)\n```", re.MULTILINE | re.DOTALL)


def readme_test_command() -> str:
    found = TEST_BLOCK.search((REPO / "README.md").read_text())
    assert found is not None, "the README has no test command under 'Tests —'"
    return found["command"].strip()


def test_ci_runs_the_readmes_test_command_and_nothing_after_it() -> None:
    lines = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line.strip()]
    assert lines[-1] == readme_test_command()


def test_the_test_command_runs_every_test_once() -> None:
    """Its parts' markers cover the whole suite between them: the `alone` tests in the second
    part, every other test in the first."""
    command = readme_test_command()
    assert '-m "not alone"' in command and "-m alone" in command
