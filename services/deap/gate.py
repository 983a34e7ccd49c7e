"""The high-voltage gate of the deap service (pure): HV may be on only while every condition
holds *now*, and after the gate closes it stays closed until an explicit re-arm.

The conditions, evaluated on every setpoint update: the emergency stop not latched, the commander
holding the run present and heard, a lease from it that is still running (renewed by the trial's
own progress), a commanded mode other than off, a live whisker stream (in every mode), and a
board link that has been healthy since the last arm. Any of them failing closes the gate and
disarms it; a fault reported by the shell (the link lost, the board's watchdog tripped, the
updates stalled past that watchdog, an unexpected error) disarms it too. Only an arm — a command
that says so, or the operator's `bellabot ctl deap arm` — opens it again, and only if the
conditions hold at that moment.
"""

from __future__ import annotations

from dataclasses import dataclass

from bellabot.common.wire.messages import DeapMode

NEVER_ARMED = "never armed"
COMMANDED_OFF = "commanded off"


@dataclass(frozen=True)
class GateInputs:
    """What the gate looks at, on the monotonic clock (s)."""

    now: float
    mode: DeapMode
    lease_until: float
    last_frame: float
    link_up: bool
    # Why the emergency stop holds HV off ("" when released), and why the commander holding
    # the run does not let HV be on ("" when it is present and heard).
    estop: str = ""
    commander: str = ""


class HvGate:
    """Open only while armed and every condition holds; any closing disarms (latched)."""

    def __init__(self, stream_silence_s: float) -> None:
        if stream_silence_s <= 0:
            raise ValueError("stream_silence_s must be positive")
        self.stream_silence_s = stream_silence_s
        self.armed = False
        self.disarmed_because = NEVER_ARMED

    def unmet(self, inputs: GateInputs) -> str:
        """The first condition that does not hold now, or "" if all do."""
        if inputs.estop:
            return inputs.estop
        if inputs.commander:
            return inputs.commander
        if not inputs.link_up:
            return "board link down"
        if inputs.now - inputs.last_frame > self.stream_silence_s:
            return f"whisker stream silent for more than {self.stream_silence_s:g} s"
        if inputs.mode is DeapMode.OFF:
            return COMMANDED_OFF
        if inputs.now > inputs.lease_until:
            return "controller lease expired"
        return ""

    def update(self, inputs: GateInputs) -> str:
        """ "" if HV may be on now, else why not. A condition failing while armed disarms."""
        reason = self.unmet(inputs)
        if reason and self.armed:
            self.disarm(reason)
        if reason:
            return reason
        return "" if self.armed else f"not armed since: {self.disarmed_because}"

    def arm(self, inputs: GateInputs) -> str:
        """Arm if every condition holds now; "" on success, else why the arm is refused."""
        reason = self.unmet(inputs)
        if not reason:
            self.armed = True
        return reason

    def disarm(self, reason: str) -> None:
        """A fault (or a condition failing): HV stays off until the next successful arm."""
        self.armed = False
        self.disarmed_because = reason
