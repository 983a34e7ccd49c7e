"""Starting one service process: load and validate its config, open its runtime, serve, close."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel

from bellabot.common.config import read_mapping, validate
from bellabot.common.service import ServiceRuntime
from bellabot.common.zenoh_session import ZenohSettings

ConfigT = TypeVar("ConfigT", bound=BaseModel)


def load_service_config(
    model: type[ConfigT], path: Path | None, overrides: dict[str, Any]
) -> ConfigT:
    """The config file's fields (if any), with the flags that were given on top."""
    data = read_mapping(path) if path is not None else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    return validate(model, data, str(path) if path else "flags")


def configure_logging(service: str) -> None:
    logging.basicConfig(
        level=logging.INFO,
        format=f"%(asctime)s {service}[%(process)d] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )


def serve(
    name: str,
    rig: str,
    settings: ZenohSettings,
    body: Callable[[ServiceRuntime], None],
) -> int:
    """Run `body(runtime)` inside an open runtime; SIGINT/SIGTERM end it; always close."""
    configure_logging(name)
    runtime = ServiceRuntime(name, rig, settings)
    runtime.install_signal_handlers()
    if not runtime.open():
        return 0
    try:
        body(runtime)
    finally:
        runtime.close()
    return 0
