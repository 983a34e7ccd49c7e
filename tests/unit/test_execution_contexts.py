"""Every handler a service runs on zenoh's thread (`inline=True`) is one that
common/runtime/service.py's docstring names and justifies: a new one fails here until it is."""

from __future__ import annotations

import ast
from pathlib import Path

from bellabot.common.runtime import service
from bellabot.common.wire import topics

REPO = Path(__file__).resolve().parents[2]
# (module, the subscribe call's topic argument) of each inline subscription the docstring names.
JUSTIFIED = {
    ("services/learner/service.py", "topics.CONTACT"),
    ("services/learner/service.py", "topics.OBSERVATION"),  # the update first, the disk after
    ("services/deap/service.py", "topics.WHISKER_STREAM"),  # each frame only stamps it alive
    ("services/orchestrator/rig.py", "topic"),  # its inbound topics, all but estop
    ("services/orchestrator/rig.py", "topics.HEALTH"),
    ("common/runtime/service.py", "topics.HEALTH"),  # follow_commander's heartbeat
}


def inline_subscriptions(path: Path) -> set[tuple[str, str]]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "subscribe"
            and any(
                k.arg == "inline" and isinstance(k.value, ast.Constant) and k.value.value
                for k in node.keywords
            )
        ):
            found.add((str(path.relative_to(REPO)), ast.unparse(node.args[0])))
    return found


def test_every_inline_subscription_is_named_in_the_runtimes_docstring() -> None:
    modules = [*(REPO / "services").rglob("*.py"), *(REPO / "common").rglob("*.py")]
    found = set().union(*(inline_subscriptions(path) for path in modules))
    assert found == JUSTIFIED
    doc = service.__doc__ or ""
    for topic in (topics.CONTACT, topics.ESTOP):
        assert f"`{topic.path}`" in doc
    assert "follow_commander" in doc and "Mailbox" in doc
