"""The pilot's compute time as a distribution: a lognormal with the paper's mean and 99th percentile.

The paper (Section on delays, a Raspberry Pi 4): "the average computing delay is around 24 milliseconds
(99-th percentile is 40 ms)". Two figures fix a two-parameter lognormal exactly: with z = 2.326 (the
standard normal's 99th percentile) and r = p99 / mean = 40 / 24, the log-sd s solves z s - s^2 / 2 = ln r,
so s = z - sqrt(z^2 - 2 ln r) = 0.2311, and mu = ln(mean) - s^2 / 2. For another nominal compute time the
shape is kept (mean = nominal, p99 = nominal x 40 / 24): a slower computer is slower in proportion. The
paper gives no more of its distribution (no minimum, no tail beyond p99); a lognormal is the usual model of
a positive, right-skewed service time, and it has no floor: its 0.1th percentile is ~0.47 x the mean.

`ComputeTimes(seed).draw(mean_s)` draws one frame's compute time; numpy only (this runs on the car).
"""

from __future__ import annotations

import math

import numpy as np

Z99 = 2.3263478740408408  # the standard normal's 99th percentile
PAPER_MEAN_S = 0.024  # the paper's mean compute time on a Raspberry Pi 4
PAPER_P99_S = 0.040  # its 99th percentile
P99_OVER_MEAN = PAPER_P99_S / PAPER_MEAN_S


def lognormal_sigma(p99_over_mean: float = P99_OVER_MEAN) -> float:
    """The log-sd s of a lognormal whose 99th percentile is `p99_over_mean` times its mean."""
    r = float(p99_over_mean)
    if not (math.isfinite(r) and 1.0 < r < math.exp(Z99 * Z99 / 2.0)):
        raise ValueError(f"p99 / mean must be in (1, {math.exp(Z99 * Z99 / 2.0):.1f}), got {p99_over_mean!r}")
    return Z99 - math.sqrt(Z99 * Z99 - 2.0 * math.log(r))


class ComputeTimes:
    """Seeded per-frame compute times: lognormal, mean `mean_s`, p99 = P99_OVER_MEAN x mean_s.

    Draws are of a unit-mean lognormal, scaled by the mean asked for, so changing the nominal compute time
    between frames (a hot swap) keeps the stream. Deterministic for its seed; drawn in batches for speed.
    """

    def __init__(self, seed: int, *, p99_over_mean: float = P99_OVER_MEAN, batch: int = 512) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch!r}")
        self.seed = seed
        self.sigma = lognormal_sigma(p99_over_mean)
        self._mu = -self.sigma * self.sigma / 2.0  # unit mean: exp(mu + s^2 / 2) = 1
        self._rng = np.random.default_rng(seed)
        self._batch = batch
        self._buffer: list[float] = []
        self._next = 0

    def draw(self, mean_s: float) -> float:
        """One frame's compute time (s) for a nominal (mean) compute time `mean_s` >= 0."""
        if self._next >= len(self._buffer):
            self._buffer = self._rng.lognormal(self._mu, self.sigma, self._batch).tolist()
            self._next = 0
        unit = self._buffer[self._next]
        self._next += 1
        return mean_s * unit
