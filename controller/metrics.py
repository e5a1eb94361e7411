"""Metrics of the paper (Lu & Shimodaira 2019, Sec. 4) and helpers to compute them.

All motion arguments are (n, 3) rotation vectors at ``fs`` Hz; reference first, then
prediction.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import welch
from scipy.spatial.transform import Rotation

from headsync.core.rates import FRAME_RATE_HZ


def sparc(speed: np.ndarray, fs: float, padlevel: int = 4, fc: float = 10.0,
          amp_th: float = 0.05) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015).

    Follows the authors' reference implementation step by step: zero-pad to
    2^(ceil(log2 n) + padlevel) points, magnitude spectrum normalised by its maximum, keep
    f <= fc, then the contiguous band from the first to the last bin >= amp_th, and return
    minus the arc length of that curve with frequency normalised by the band's width.

    A profile with no change in speed (constant or all zero, or shorter than two samples)
    has nothing to measure: the normalisation is 0/0. This returns 0.0 for it, the value of
    a perfectly smooth (motionless) trajectory, without warnings. The same holds when the
    selected band is a single bin.

    Args:
        speed: 1-D speed profile (e.g. :func:`angular_speed`).
        fs: sampling rate in Hz.
        padlevel: zero-padding level.
        fc: highest frequency considered, Hz.
        amp_th: amplitude threshold on the normalised spectrum.

    Returns:
        SPARC (<= 0; more negative is less smooth).
    """
    speed = np.asarray(speed, dtype=float).ravel()
    if speed.size < 2 or not np.all(np.isfinite(speed)) or np.ptp(speed) == 0.0:
        return 0.0
    nfft = int(pow(2, np.ceil(np.log2(len(speed))) + padlevel))
    f = np.arange(0, fs, fs / nfft)
    mf = np.abs(np.fft.fft(speed, nfft))
    mf = mf / mf.max()
    keep = f <= fc
    f_sel, mf_sel = f[keep], mf[keep]
    above = np.flatnonzero(mf_sel >= amp_th)
    if above.size < 2:
        return 0.0
    f_sel = f_sel[above[0]: above[-1] + 1]
    mf_sel = mf_sel[above[0]: above[-1] + 1]
    width = f_sel[-1] - f_sel[0]
    return float(-np.sum(np.sqrt((np.diff(f_sel) / width) ** 2 + np.diff(mf_sel) ** 2)))


def angular_speed(rotvec: np.ndarray, fs: float = FRAME_RATE_HZ) -> np.ndarray:
    """Magnitude of angular velocity (rad/s) between consecutive samples, length n - 1.

    Uses the relative rotation R[k+1] R[k]^-1, so it is correct for large rotations too.
    """
    rotvec = np.asarray(rotvec, dtype=float)
    if len(rotvec) < 2:
        return np.zeros(0)
    r = Rotation.from_rotvec(rotvec)
    rel = r[1:] * r[:-1].inv()
    return np.linalg.norm(rel.as_rotvec(), axis=1) * fs


def mse(reference: np.ndarray, prediction: np.ndarray) -> float:
    """Plain mean squared error over all frames and axes."""
    ref, pred = _pair(reference, prediction)
    return float(np.mean((pred - ref) ** 2))


def normalised_mse(reference: np.ndarray, prediction: np.ndarray,
                   variance: np.ndarray | None = None) -> float:
    """MSE per axis divided by the reference's variance per axis, averaged over axes.

    This is the paper's training loss. ``variance`` may be given (e.g. the training set's)
    so scores over short clips are comparable; axes with zero variance are left out.
    """
    ref, pred = _pair(reference, prediction)
    var = ref.var(axis=0) if variance is None else np.asarray(variance, dtype=float)
    ok = var > 0
    if not ok.any():
        return float(np.mean((pred - ref) ** 2))
    return float(np.mean(np.mean((pred - ref) ** 2, axis=0)[ok] / var[ok]))


def _first_canonical_correlation(x: np.ndarray, y: np.ndarray, tol: float = 1e-10) -> float:
    """Largest canonical correlation of two centred blocks; None if either is constant."""
    x = x - x.mean(axis=0)
    y = y - y.mean(axis=0)
    ux, sx, _ = np.linalg.svd(x, full_matrices=False)
    uy, sy, _ = np.linalg.svd(y, full_matrices=False)
    rx = int(np.sum(sx > tol * max(sx.max(initial=0.0), 1e-300))) if sx.max(initial=0) > 0 else 0
    ry = int(np.sum(sy > tol * max(sy.max(initial=0.0), 1e-300))) if sy.max(initial=0) > 0 else 0
    if rx == 0 or ry == 0:
        return float("nan")
    s = np.linalg.svd(ux[:, :rx].T @ uy[:, :ry], compute_uv=False)
    return float(min(1.0, s[0]))


def local_cca(reference: np.ndarray, prediction: np.ndarray, window: int = 50,
              hop: int = 25) -> float:
    """Mean first canonical correlation over ``window``-frame windows every ``hop`` frames.

    The paper's local CCA: 500 ms windows with 250 ms overlap at 100 Hz. Windows in which
    either signal is constant (no variance in any direction) have no defined correlation and
    are left out of the mean; if every window is constant the result is 0.0.
    """
    ref, pred = _pair(reference, prediction)
    values = []
    for start in range(0, max(len(ref) - window, 0) + 1, hop):
        seg_r, seg_p = ref[start:start + window], pred[start:start + window]
        if len(seg_r) < 2:
            continue
        c = _first_canonical_correlation(seg_r, seg_p)
        if np.isfinite(c):
            values.append(c)
    return float(np.mean(values)) if values else 0.0


def symmetrised_kl(reference: np.ndarray, prediction: np.ndarray, bins: int = 50,
                   smoothing: float = 1e-6) -> float:
    """Symmetrised KL divergence KL(P||Q) + KL(Q||P) of the motion distributions.

    How: per axis, a histogram of ``bins`` equal bins over the range spanned by both signals
    together; each histogram normalised to probabilities with ``smoothing`` added to every bin
    (so empty bins do not give infinities) and renormalised; the symmetrised divergence in
    nats per axis, averaged over the three axes. Identical inputs give exactly 0.
    """
    ref, pred = _pair(reference, prediction)
    total = 0.0
    for k in range(ref.shape[1]):
        lo = min(ref[:, k].min(), pred[:, k].min())
        hi = max(ref[:, k].max(), pred[:, k].max())
        if hi <= lo:
            continue
        p, _ = np.histogram(ref[:, k], bins=bins, range=(lo, hi))
        q, _ = np.histogram(pred[:, k], bins=bins, range=(lo, hi))
        p = p / p.sum() + smoothing
        q = q / q.sum() + smoothing
        p, q = p / p.sum(), q / q.sum()
        total += float(np.sum(p * np.log(p / q)) + np.sum(q * np.log(q / p)))
    return total / ref.shape[1]


def hf_power_share(motion: np.ndarray, fs: float = FRAME_RATE_HZ, cutoff_hz: float = 5.0,
                   nperseg: int = 256) -> float:
    """Share of power above ``cutoff_hz`` (Welch PSD, summed over axes): the paper's rule
    for choosing the moving-average window and Gaussian sigma."""
    x = np.asarray(motion, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    f, pxx = welch(x, fs=fs, nperseg=min(nperseg, len(x)), axis=0, detrend="constant")
    total = float(pxx.sum())
    return float(pxx[f > cutoff_hz].sum() / total) if total > 0 else 0.0


def speaking_regions(vad: np.ndarray, min_frames: int = 1) -> list[slice]:
    """Contiguous runs where the voice-activity mask is true, at least ``min_frames`` long."""
    mask = np.asarray(vad, dtype=bool).ravel()
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)
            if b - a >= min_frames]


def evaluate(reference: np.ndarray, prediction: np.ndarray, vad: np.ndarray | None = None,
             fs: float = FRAME_RATE_HZ) -> dict[str, float]:
    """All metrics of the paper, restricted to speaking regions when ``vad`` is given.

    MSE, normalised MSE and KL are pooled over the selected frames; local CCA and SPARC are
    computed per speaking region (windows do not straddle a pause) and averaged, weighted by
    region length; SPARC is the absolute value (as the paper reports it) for reference and
    prediction.
    """
    ref, pred = _pair(reference, prediction)
    regions = [slice(0, len(ref))] if vad is None else speaking_regions(vad[:len(ref)], 2)
    if not regions:
        raise ValueError("the voice-activity mask has no speaking region")
    sel_r = np.concatenate([ref[r] for r in regions])
    sel_p = np.concatenate([pred[r] for r in regions])
    weights = np.array([r.stop - r.start for r in regions], dtype=float)

    def weighted(fn) -> float:
        return float(np.average([fn(r) for r in regions], weights=weights))

    return {
        "frames": len(sel_r),
        "mse": mse(sel_r, sel_p),
        "normalised_mse": normalised_mse(sel_r, sel_p),
        "local_cca": weighted(lambda r: local_cca(ref[r], pred[r])),
        "symmetrised_kl": symmetrised_kl(sel_r, sel_p),
        "sparc_reference": weighted(lambda r: abs(sparc(angular_speed(ref[r], fs), fs))),
        "sparc_prediction": weighted(lambda r: abs(sparc(angular_speed(pred[r], fs), fs))),
        "hf_share_reference": hf_power_share(sel_r, fs),
        "hf_share_prediction": hf_power_share(sel_p, fs),
    }


def _pair(reference: np.ndarray, prediction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.asarray(reference, dtype=float)
    pred = np.asarray(prediction, dtype=float)
    if ref.ndim == 1:
        ref = ref[:, None]
    if pred.ndim == 1:
        pred = pred[:, None]
    if ref.shape != pred.shape:
        raise ValueError(f"reference {ref.shape} and prediction {pred.shape} differ in shape")
    return ref, pred
