"""models/training/sharper.py: test motion with people's share of power above 2 Hz."""

import numpy as np

from headsync.models.training.sharper import gains_for_share, share_above_2hz, sharpen

FS = 100.0


def _tone(hz: float, n: int = 3000) -> np.ndarray:
    t = np.arange(n) / FS
    return np.stack([np.sin(2 * np.pi * hz * t + k) for k in range(3)], axis=1) * 0.05


def test_the_band_above_2_hz_is_raised_and_slow_motion_left_alone():
    slow, fast = _tone(0.5), _tone(4.0)
    gains = np.array([3.0, 2.0, 1.0])
    # within 2 % of the amplitude at the ends (the reflection keeps value and slope),
    # 0.2 % a second in
    np.testing.assert_allclose(sharpen(slow, gains), slow, atol=0.02 * 0.05)
    np.testing.assert_allclose(sharpen(slow, gains)[100:-100], slow[100:-100], atol=0.002 * 0.05)
    mid = slice(500, 2500)  # away from the reflected ends
    ratio = sharpen(fast, gains)[mid].std(axis=0) / fast[mid].std(axis=0)
    np.testing.assert_allclose(ratio, gains, rtol=0.02)


def test_gains_give_the_motion_the_target_share_per_axis():
    rng = np.random.default_rng(3)
    # smooth random motion: white noise through a moving average, like a head's drift
    motions = [np.cumsum(rng.normal(0, 1e-3, (2000, 3)), axis=0)
               + np.convolve(rng.normal(0, 0.01, 2019), np.ones(20) / 20, "valid")[:, None]
               for _ in range(4)]
    before = share_above_2hz(motions)
    target = np.minimum(3.0 * before, 0.5)
    gains = gains_for_share(motions, target)
    assert np.all(gains > 1.0)
    np.testing.assert_allclose(share_above_2hz([sharpen(m, gains) for m in motions]), target,
                               rtol=1e-3)
