"""A whisker stream without a rig: whisker frames put on the rig's stream key at a steady rate,
with the stream topic's QoS, for tests of what listens to the stream (`bellabot view`).

    python frame_publisher.py ENDPOINT RIG RATE_HZ SECONDS

Stops by itself after SECONDS; a test that is done sooner kills it (it keeps no state to save,
and sets no signal handler: an Event set from one can deadlock a loop that waits on it).
"""

from __future__ import annotations

import sys
import time

from bellabot.common.runtime.service import BEST_EFFORT, CONGESTION, PRIORITY, RELIABLE
from bellabot.common.runtime.session import Mode, ZenohSettings, open_when_reachable
from bellabot.common.wire import topics
from bellabot.common.wire.codec import encode
from bellabot.common.wire.messages import WhiskerFrameMsg

WHISKERS = 20
# The router may still be starting.
CONNECT_TIMEOUT_S = 20.0


def frame(seq: int) -> WhiskerFrameMsg:
    """Frame `seq` of the stream: every whisker a little deflected, stamped now."""
    return WhiskerFrameMsg(
        seq=seq,
        t_device_us=seq * 2000,
        t_ns=time.time_ns(),
        hall=[[3 * w + seq % 7, -4 * w] for w in range(WHISKERS)],
        angle_deg=[0.5 * w for w in range(WHISKERS)],
    )


def main(endpoint: str, rig: str, rate_hz: float, seconds: float) -> None:
    topic = topics.WHISKER_STREAM
    settings = ZenohSettings(Mode.CLIENT, connect=(endpoint,))
    with open_when_reachable(settings, CONNECT_TIMEOUT_S) as session:
        publisher = session.declare_publisher(
            topic.key(rig),
            congestion_control=CONGESTION[topic.congestion],
            priority=PRIORITY[topic.priority],
            reliability=RELIABLE if topic.reliable else BEST_EFFORT,
        )
        period = 1.0 / rate_hz
        started = time.monotonic()
        sent = 0
        while time.monotonic() - started < seconds:
            publisher.put(encode(frame(sent)))
            sent += 1
            time.sleep(max(0.0, started + sent * period - time.monotonic()))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]))
