"""The paper's rule for fair baselines: pick the moving-average window and the Gaussian sigma
whose outputs have the same share of power above 5 Hz as a target (the proposed filter's
output), so all filters remove about as much high-frequency motion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from headsync.controller.filters.fir import gaussian, moving_average
from headsync.controller.metrics import hf_power_share


@dataclass(frozen=True)
class HfMatch:
    """Moving-average window and Gaussian sigma matched to a target >5 Hz power share."""
    target_share: float
    mva_window: int
    mva_share: float
    gaussian_sigma: float
    gaussian_share: float


def match_hf_share(motion: np.ndarray, target_share: float, cutoff_hz: float = 5.0,
                   max_window: int = 301, sigma_range: tuple[float, float] = (0.3, 60.0)
                   ) -> HfMatch:
    """Choose the MVA window (integer search) and Gaussian sigma (bisection on a monotone
    share) whose filtered ``motion`` comes closest to ``target_share`` above ``cutoff_hz``."""
    def share(f) -> float:
        return hf_power_share(f.offline(motion), cutoff_hz=cutoff_hz)

    windows = np.arange(1, max_window + 1)
    shares = np.array([share(moving_average(int(w))) for w in windows])
    best_w = int(windows[np.argmin(np.abs(shares - target_share))])

    lo, hi = sigma_range
    for _ in range(40):  # the share falls as sigma grows; geometric bisection
        mid = float(np.sqrt(lo * hi))
        if share(gaussian(mid)) > target_share:
            lo = mid
        else:
            hi = mid
    sigma = min((lo, hi), key=lambda s: abs(share(gaussian(s)) - target_share))
    return HfMatch(target_share, best_w, float(shares[best_w - 1]), round(sigma, 3),
                   share(gaussian(round(sigma, 3))))
