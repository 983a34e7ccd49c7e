"""Contact detection on the whisker stream (pure): threshold out re-afferent noise, then call a
contact when one whisker stays above threshold for N consecutive samples.

The threshold per whisker comes from a baseline recorded while whisking freely (no contact): the
self-motion noise floor. A signal below threshold is set to zero, as in the paper. The signal is
the deflection from each axis's resting level (a Hall IC reads an offset at rest, and it drifts
as the board warms): the baseline's mean, then followed on quiet frames (`RestingLevel`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class DetectorParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # Samples in a row above threshold that make a contact (2 ms each at 500 Hz).
    samples_above: int = Field(default=5, ge=1, le=500)
    # Threshold = margin × the baseline's high quantile of |Hall| per whisker, at least min_counts.
    margin: float = Field(default=2.0, ge=1.0, le=20)
    quantile: float = Field(default=0.999, gt=0.5, le=1.0)
    min_counts: float = Field(default=300.0, ge=0)
    # After a contact, ignore further contacts for this many samples (the recoil).
    refractory_samples: int = Field(default=250, ge=0)
    # The resting level follows a whisker's quiet frames with this time constant, in samples
    # (2 s at 500 Hz): a drift of tens of counts a minute is followed within a count or two,
    # while the few frames of a contact's rise move it by a fraction of a count.
    follow_samples: int = Field(default=1000, ge=1, le=1_000_000)


@dataclass(frozen=True)
class Detection:
    whisker: int
    onset_index: int
    magnitude: float


def magnitude(hall_counts: np.ndarray) -> np.ndarray:
    """|Hall deflection| per whisker, from the two axes (computed in float64)."""
    hall = np.asarray(hall_counts)
    return np.hypot(hall[..., 0], hall[..., 1], dtype=np.float64)


def thresholds_from_baseline(samples: np.ndarray, params: DetectorParams) -> np.ndarray:
    """samples: (n_samples, whiskers) magnitudes recorded while whisking freely."""
    floor = np.quantile(samples, params.quantile, axis=0)
    return np.maximum(params.margin * floor, params.min_counts)


class RestingLevel:
    """Each whisker's two axes at rest (counts): the baseline's mean, then followed on the frames
    where that whisker is quiet (its deflection within the baseline's noise floor, the threshold
    over the margin), so that neither an offset nor its slow drift reads as a deflection."""

    def __init__(self, baseline_hall: np.ndarray, params: DetectorParams) -> None:
        """baseline_hall: (n_samples, whiskers, 2) counts recorded while whisking freely."""
        samples = np.asarray(baseline_hall, dtype=float)
        self.level = samples.mean(axis=0)
        self.thresholds = thresholds_from_baseline(magnitude(samples - self.level), params)
        self._quiet_below = self.thresholds / params.margin
        self._weight = 1.0 / params.follow_samples

    def deflection(self, hall_counts: np.ndarray) -> np.ndarray:
        """(whiskers, 2) counts from the resting level (float64: the level is)."""
        return np.subtract(hall_counts, self.level)

    def follow(self, deflection: np.ndarray, magnitudes: np.ndarray) -> None:
        """One frame's deflection and its magnitudes: the quiet whiskers' levels move toward it
        (in place, masked: no copies of the quiet rows on the 500 Hz path)."""
        quiet = np.less(magnitudes, self._quiet_below)[:, None]
        np.add(self.level, self._weight * deflection, out=self.level, where=quiet)


class ContactDetector:
    """Feeds on one frame of magnitudes at a time; returns a Detection when a contact is called.

    Most frames have no whisker above threshold; those only reset the runs (once) and return,
    so the 500 Hz feed costs one comparison per frame outside contacts.
    """

    def __init__(self, thresholds: np.ndarray, params: DetectorParams) -> None:
        self.thresholds = np.asarray(thresholds, dtype=float)
        self.params = params
        self.run = np.zeros(len(self.thresholds), dtype=int)
        self.peak = np.zeros(len(self.thresholds))
        self.index = 0
        self.quiet_until = -1
        self._counting = False  # some run or peak is non-zero

    def feed(self, magnitudes: np.ndarray) -> Detection | None:
        index = self.index
        self.index += 1
        above = np.greater(magnitudes, self.thresholds)
        if not np.count_nonzero(above):
            if self._counting:
                self.run[:] = 0
                self.peak[:] = 0.0
                self._counting = False
            return None
        self._counting = True
        self.run = np.where(above, self.run + 1, 0)
        self.peak = np.where(above, np.maximum(self.peak, magnitudes), 0.0)
        if index < self.quiet_until:
            return None
        ready = np.flatnonzero(self.run >= self.params.samples_above)
        if not len(ready):
            return None
        whisker = int(ready[np.argmax(self.peak[ready])])
        self.quiet_until = index + self.params.refractory_samples
        onset = index - int(self.run[whisker]) + 1
        self.run[:] = 0
        return Detection(whisker=whisker, onset_index=onset, magnitude=float(self.peak[whisker]))
