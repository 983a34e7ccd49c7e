"""The hot paths' clamp holds values as np.clip does, in place when asked."""

from __future__ import annotations

import numpy as np

from bellabot.common.science.clamp import clamp


def test_clamp_is_np_clip_and_writes_into_out_when_given() -> None:
    values = np.random.default_rng(4).normal(0.0, 3.0, (20, 2))
    expected = np.clip(values, -1.5, 2.0)
    assert np.array_equal(clamp(values, -1.5, 2.0), expected)
    assert not np.array_equal(values, expected), "without out, the input is left as it was"
    held = clamp(values, -1.5, 2.0, out=values)
    assert held is values and np.array_equal(values, expected)
