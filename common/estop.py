"""The emergency stop's latch, as the deap and the neck services each hold it.

`bellabot ctl estop` reaches both services directly (not through the orchestrator). Any engage
latches; only a release unlatches. The latch is kept in a file when the service's config names
one, so a service that restarts while latched comes up latched; a file that cannot be read
latches too (a latch that might have been lost is a latch).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from pathlib import Path

from bellabot.common.persist import write_json_atomic
from bellabot.common.wire.messages import EstopMsg

# How every refusal the latch causes begins (the deap's and the neck's).
ESTOP_LATCHED = "estop latched"


class EstopLatch:
    """Engaged or not, with who engaged it and when; persisted where a path is given."""

    def __init__(self, path: Path | None, log: logging.Logger) -> None:
        self.path = path
        self.log = log
        # Why the latch holds ("" when released): who engaged it and when.
        self.why = self._restored()

    @property
    def engaged(self) -> bool:
        return bool(self.why)

    def apply(self, command: EstopMsg) -> bool:
        """Engage or release; True if the latch changed."""
        if command.engage:
            if self.engaged:
                return False
            when = dt.datetime.now(dt.UTC).strftime("%H:%M:%S UTC")
            who = command.sender or "an unstamped sender"
            self.why = f"{ESTOP_LATCHED} by {who} at {when}"
        else:
            if not self.engaged:
                return False
            self.why = ""
        self._keep()
        return True

    def _restored(self) -> str:
        if self.path is None or not self.path.exists():
            return ""
        try:
            kept = json.loads(self.path.read_text())
            return str(kept["why"]) if kept["engaged"] else ""
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.log.error("estop: cannot read %s (%s): latched until released", self.path, exc)
            return f"{ESTOP_LATCHED}: its file {self.path} could not be read"

    def _keep(self) -> None:
        if self.path is None:
            return
        try:
            write_json_atomic(self.path, {"engaged": self.engaged, "why": self.why})
        except OSError as exc:
            self.log.error("estop: cannot keep the latch in %s: %s", self.path, exc.strerror)
