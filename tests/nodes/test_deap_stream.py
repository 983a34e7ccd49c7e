"""The deap service hears the 500 Hz whisker stream on zenoh's thread: each frame marks the
stream alive without waking the service's loop (500 wake-ups a second took 15 % of a core in
the demo). The stream's silence still closes the gate: that is the loop's, at each update."""

from __future__ import annotations

import math
import time

from support import free_port, holding, wait_until

from bellabot.common.devices.deap_board.fake import FakeDeapBoard
from bellabot.common.runtime.service import ServiceRuntime
from bellabot.common.runtime.session import Mode, ZenohSettings
from bellabot.common.wire import topics
from bellabot.common.wire.messages import WhiskerFrameMsg
from bellabot.services.deap.service import DeapConfig, DeapService, hear_the_stream


def test_each_frame_marks_the_stream_alive_with_the_loop_not_running() -> None:
    settings = ZenohSettings(Mode.PEER, connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",))
    runtime = ServiceRuntime("deap", "runtime", settings, host="here")
    assert runtime.open()
    try:
        config = DeapConfig()
        service = DeapService(
            runtime, config, FakeDeapBoard(config.channels), holding(time.monotonic())
        )
        hear_the_stream(runtime, service)
        stream = runtime.publisher(topics.WHISKER_STREAM)
        assert service.controller.last_frame == -math.inf
        for seq in range(1, 4):
            before = time.monotonic()
            stream.put(
                WhiskerFrameMsg(
                    seq=seq, t_device_us=seq, t_ns=seq, hall=[[0, 0]] * 20, angle_deg=[0.0] * 20
                )
            )
            assert wait_until(lambda before=before: service.controller.last_frame >= before, 5.0), (
                f"frame {seq} was not heard without the loop"
            )
    finally:
        runtime.close()
