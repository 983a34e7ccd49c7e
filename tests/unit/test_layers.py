"""The layers hold: importing the whole science or the whole wire loads no zenoh, no serial port,
no OpenCV, no cryptography and no matplotlib (a fresh interpreter, every module imported)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("zenoh", "serial", "cv2", "cryptography", "matplotlib", "mcap", "typer", "rich")
PROBE = """
import importlib, json, pkgutil, sys
package = importlib.import_module({package!r})
for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
    importlib.import_module(module.name)
print(json.dumps(sorted({{name.split(".")[0] for name in sys.modules}})))
"""


@pytest.mark.parametrize("package", ["bellabot.common.science", "bellabot.common.wire"])
def test_a_pure_layer_imports_nothing_heavy(package: str) -> None:
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(package=package)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    loaded = set(json.loads(done.stdout))
    assert not loaded & set(HEAVY), f"{package} loads {sorted(loaded & set(HEAVY))}"
