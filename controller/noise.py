"""The paper's two noise models, seeded (Lu & Shimodaira 2019, Sec. 3.1).

- Frame dropout: in each consecutive ``window`` frames, ``rate`` of the frames (chosen at
  random) are set to zero in all three trajectories.
- Additive Gaussian noise N(0, sigma) on data normalised per axis; on raw data that is
  noise of ``sigma`` times each axis' standard deviation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

NOISE_KINDS = ("dropout", "gaussian")


def dropout_noise(motion: np.ndarray, rng: np.random.Generator, rate: float = 0.5,
                  window: int = 50) -> np.ndarray:
    """Zero ``round(rate * window)`` random frames of every ``window``-frame block.

    A final partial block drops the same share of its frames. Zero is the neutral pose for
    raw rotation vectors and the mean for normalised data.
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"dropout rate must be in [0, 1], got {rate}")
    out = np.array(motion, dtype=float, copy=True)
    for start in range(0, len(out), window):
        n = min(window, len(out) - start)
        k = round(rate * n)
        drop = rng.choice(n, size=k, replace=False)
        out[start + drop] = 0.0
    return out


def gaussian_noise(motion: np.ndarray, rng: np.random.Generator, sigma: float = 0.2,
                   std: np.ndarray | None = None) -> np.ndarray:
    """Add N(0, sigma) noise in units of the per-axis ``std`` (default: the data's own)."""
    motion = np.asarray(motion, dtype=float)
    scale = motion.std(axis=0) if std is None else np.asarray(std, dtype=float)
    return motion + rng.normal(0.0, sigma, size=motion.shape) * scale


def add_noise(kind: str, motion: np.ndarray, seed: int, **params: Any) -> np.ndarray:
    """Dispatch on ``kind`` ("dropout" or "gaussian") with a seeded generator."""
    rng = np.random.default_rng(seed)
    if kind == "dropout":
        return dropout_noise(motion, rng, **params)
    if kind == "gaussian":
        return gaussian_noise(motion, rng, **params)
    raise ValueError(f"unknown noise kind {kind!r} (choose from {', '.join(NOISE_KINDS)})")
