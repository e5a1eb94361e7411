"""Metrics of the paper (Lu & Shimodaira 2019, Sec. 4) and helpers to compute them.

All motion arguments are (n, 3) rotation vectors at ``fs`` Hz; reference first, then
prediction.

Memory is bounded by design: :func:`evaluate` never makes a copy of the selected frames or
a transform of a whole file. Pooled figures (MSE, KL, >5 Hz share) are reduced chunk by chunk
(``CHUNK_FRAMES``), local CCA is computed on batches of its 0.5 s windows, and SPARC on
windows of at most ``SPARC_WINDOW_S`` (an FFT over a whole long file, padded 16-fold, is what
once made ``headsync evaluate`` on 10 M frames need 16 GB).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from scipy.signal import welch
from scipy.spatial.transform import Rotation

from headsync.core.rates import FRAME_RATE_HZ

# Frames per step of the streaming reductions (a few MB of temporaries each).
CHUNK_FRAMES = 65536
# SPARC is computed on windows of at most this length (its value depends on the length of
# the profile, so only equal segments compare; `headsync sim` uses the same windows).
SPARC_WINDOW_S = 5.0
# Local CCA windows per batched SVD.
_CCA_BATCH = 1024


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


def windowed_sparc(motion: np.ndarray, fs: float = FRAME_RATE_HZ,
                   window_s: float = SPARC_WINDOW_S) -> float:
    """Mean SPARC of the angular speed of ``motion`` over consecutive windows of ``window_s``.

    The speed profile (:func:`angular_speed`, n - 1 values) is cut into windows of
    ``round(window_s * fs)`` values; a last shorter window is kept if at least half as long. A
    profile no longer than one window is measured whole (so short clips and speaking regions
    get the plain :func:`sparc`). The speed is computed window by window, so memory does not
    grow with the length of ``motion``.

    Returns:
        Mean SPARC of the windows (<= 0).
    """
    motion = np.asarray(motion, dtype=float)
    w = max(2, round(window_s * fs))
    n_speed = len(motion) - 1
    if n_speed <= w:
        return sparc(angular_speed(motion, fs), fs)
    step = max(1, CHUNK_FRAMES // w) * w  # speed computed for whole windows at a time
    values = []
    for c in range(0, n_speed, step):
        speed = angular_speed(motion[c:c + step + 1], fs)
        values += [sparc(speed[i:i + w], fs) for i in range(0, len(speed), w)
                   if min(w, len(speed) - i) >= w // 2]
    return float(np.mean(values))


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


def _first_cc_batch(x: np.ndarray, y: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """:func:`_first_canonical_correlation` of each window of (k, window, d) stacks at once.

    Columns of U beyond a window's rank are zeroed rather than cut off: the largest singular
    value of U_x^T U_y is the same. NaN where either window is constant.
    """
    x = x - x.mean(axis=1, keepdims=True)
    y = y - y.mean(axis=1, keepdims=True)
    ux, sx, _ = np.linalg.svd(x, full_matrices=False)
    uy, sy, _ = np.linalg.svd(y, full_matrices=False)
    masks = []
    for s in (sx, sy):
        top = s.max(axis=1, initial=0.0)
        masks.append((s > tol * np.maximum(top, 1e-300)[:, None]) & (top > 0)[:, None])
    mx, my = masks
    m = np.matmul(np.swapaxes(ux * mx[:, None, :], 1, 2), uy * my[:, None, :])
    first = np.minimum(1.0, np.linalg.svd(m, compute_uv=False)[:, 0])
    first[~(mx.any(axis=1) & my.any(axis=1))] = np.nan
    return first


def _local_cca_sum(ref: np.ndarray, pred: np.ndarray, window: int, hop: int
                   ) -> tuple[float, int]:
    """(sum, count) of the defined first canonical correlations of one region's windows."""
    n = len(ref)
    if n < 2:
        return 0.0, 0
    if n <= window:  # one window, as long as the region
        c = _first_canonical_correlation(ref, pred)
        return (c, 1) if np.isfinite(c) else (0.0, 0)
    return _batched_window_sum(ref, pred, window, hop, _first_cc_batch)


def _window_batches(ref: np.ndarray, pred: np.ndarray, window: int, hop: int
                    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(k, window, d) stacks of the ``window``-frame windows every ``hop`` frames, in batches
    of ``_CCA_BATCH`` windows (views: nothing is copied until a batch is centred)."""
    from numpy.lib.stride_tricks import sliding_window_view

    wr = sliding_window_view(ref, window, axis=0)[::hop]
    wp = sliding_window_view(pred, window, axis=0)[::hop]
    for i in range(0, len(wr), _CCA_BATCH):
        yield (np.swapaxes(wr[i:i + _CCA_BATCH], 1, 2),
               np.swapaxes(wp[i:i + _CCA_BATCH], 1, 2))


def _batched_window_sum(ref: np.ndarray, pred: np.ndarray, window: int, hop: int,
                        per_window) -> tuple[float, int]:
    """(sum, count) of the finite values ``per_window`` gives the windows, batch by batch."""
    total, count = 0.0, 0
    for wr, wp in _window_batches(ref, pred, window, hop):
        batch = per_window(wr, wp)
        ok = np.isfinite(batch)
        total += float(batch[ok].sum())
        count += int(ok.sum())
    return total, count


def local_cca(reference: np.ndarray, prediction: np.ndarray, window: int = 50,
              hop: int = 25) -> float:
    """Mean first canonical correlation over ``window``-frame windows every ``hop`` frames.

    The paper's local CCA: 500 ms windows with 250 ms overlap at 100 Hz. Windows in which
    either signal is constant (no variance in any direction) have no defined correlation and
    are left out of the mean; if every window is constant the result is 0.0. The windows are
    computed in batches, so memory does not grow with the length of the input.
    """
    ref, pred = _pair(reference, prediction)
    total, count = _local_cca_sum(ref, pred, window, hop)
    return total / count if count else 0.0


def _axis_pearson_batch(x: np.ndarray, y: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Mean over axes of the per-axis Pearson correlations of each window of (k, window, d)
    stacks. An axis constant in either window (std within ``rtol`` of its level: rounding
    only) has no correlation and is left out of its window's mean; NaN if every axis is."""
    xc = x - x.mean(axis=1, keepdims=True)
    yc = y - y.mean(axis=1, keepdims=True)
    sx = np.sqrt(np.mean(xc * xc, axis=1))
    sy = np.sqrt(np.mean(yc * yc, axis=1))
    ok = (sx > rtol * np.abs(x).max(axis=1)) & (sy > rtol * np.abs(y).max(axis=1))
    cov = np.mean(xc * yc, axis=1)
    r = np.clip(cov / np.where(ok, sx * sy, 1.0), -1.0, 1.0)
    defined = ok.sum(axis=1)
    out = np.full(len(x), np.nan)
    np.divide(np.where(ok, r, 0.0).sum(axis=1), defined, out=out, where=defined > 0)
    return out


def _local_pearson_sum(ref: np.ndarray, pred: np.ndarray, window: int, hop: int
                       ) -> tuple[float, int]:
    """(sum, count) of the defined per-window mean axis correlations of one region."""
    n = len(ref)
    if n < 2:
        return 0.0, 0
    if n <= window:  # one window, as long as the region (as local CCA)
        c = float(_axis_pearson_batch(ref[None], pred[None])[0])
        return (c, 1) if np.isfinite(c) else (0.0, 0)
    return _batched_window_sum(ref, pred, window, hop, _axis_pearson_batch)


def local_pearson(reference: np.ndarray, prediction: np.ndarray, window: int = 50,
                  hop: int = 25) -> float:
    """Mean over ``window``-frame windows every ``hop`` frames of the per-window mean of the
    per-axis Pearson correlations (pitch with pitch, yaw with yaw, roll with roll).

    The same windows as :func:`local_cca`, but each axis is compared only with the same axis
    and the sign counts: a head nodding when the reference shakes scores near 0 here, while
    the first canonical correlation finds the best combination of axes and is never
    negative. An axis constant in either window is left out of that window's mean; windows
    with no defined axis are left out; if no window is defined the result is 0.0.
    """
    ref, pred = _pair(reference, prediction)
    total, count = _local_pearson_sum(ref, pred, window, hop)
    return total / count if count else 0.0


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


def _welch_band_sums(chunks: Iterable[np.ndarray], n: int, fs: float, cutoff_hz: float,
                     nperseg: int) -> tuple[float, float]:
    """(power above ``cutoff_hz``, total power) of the Welch PSD of a long signal given in
    consecutive chunks (n samples in all), summed over its columns.

    Welch's PSD is the mean of the periodograms of half-overlapping segments; it is computed
    here on blocks of ``_WELCH_SEGMENTS`` whole segments (each block overlapping the next by
    the segments' overlap) and the blocks' sums are added, so it is scipy's ``welch`` of the
    whole signal up to summation order (exactly it when the signal fits one block).
    """
    nperseg = min(nperseg, n)
    step = nperseg - nperseg // 2  # scipy's default overlap: nperseg // 2
    block = nperseg + step * (_WELCH_SEGMENTS - 1)
    parts: list[tuple[int, float, float]] = []  # (segments, high, total) of each block
    buf = np.zeros((0, 0))

    def add(x: np.ndarray) -> None:
        f, pxx = welch(x, fs=fs, nperseg=nperseg, axis=0, detrend="constant")
        parts.append(((len(x) - nperseg) // step + 1, float(pxx[f > cutoff_hz].sum()),
                      float(pxx.sum())))

    for chunk in chunks:
        buf = chunk if not buf.size else np.concatenate([buf, chunk])
        while len(buf) >= block:
            add(buf[:block])
            buf = buf[_WELCH_SEGMENTS * step:]
    if len(buf) >= nperseg:
        add(buf)
    if len(parts) == 1:
        return parts[0][1], parts[0][2]
    return (sum(m * h for m, h, _ in parts), sum(m * t for m, _, t in parts))


_WELCH_SEGMENTS = 512


def hf_power_share(motion: np.ndarray, fs: float = FRAME_RATE_HZ, cutoff_hz: float = 5.0,
                   nperseg: int = 256) -> float:
    """Share of power above ``cutoff_hz`` (Welch PSD, summed over axes): the paper's rule
    for choosing the moving-average window and Gaussian sigma."""
    x = np.asarray(motion, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    high, total = _welch_band_sums([x], len(x), fs, cutoff_hz, nperseg)
    return high / total if total > 0 else 0.0


def speaking_regions(vad: np.ndarray, min_frames: int = 1) -> list[slice]:
    """Contiguous runs where the voice-activity mask is true, at least ``min_frames`` long."""
    mask = np.asarray(vad, dtype=bool).ravel()
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)
            if b - a >= min_frames]


def _pieces(regions: list[slice], size: int = CHUNK_FRAMES) -> Iterator[slice]:
    """Slices of at most ``size`` frames that cover ``regions`` in order."""
    for r in regions:
        for a in range(r.start, r.stop, size):
            yield slice(a, min(a + size, r.stop))


def _pooled(ref: np.ndarray, pred: np.ndarray, regions: list[slice], fs: float, bins: int = 50,
            smoothing: float = 1e-6) -> dict[str, float]:
    """MSE, normalised MSE, symmetrised KL and >5 Hz shares over the frames of ``regions``
    pooled (as if concatenated), reduced chunk by chunk: :func:`mse`,
    :func:`normalised_mse`, :func:`symmetrised_kl` and :func:`hf_power_share` of the
    concatenation, without making it."""
    n = sum(r.stop - r.start for r in regions)
    d = ref.shape[1]
    # pass 1: sums, squared errors and ranges
    sum_r = np.zeros(d)
    sq_err = np.zeros(d)
    lo = np.full(d, np.inf)
    hi = np.full(d, -np.inf)
    for s in _pieces(regions):
        r, p = ref[s], pred[s]
        sum_r += r.sum(axis=0)
        sq_err += ((p - r) ** 2).sum(axis=0)
        lo = np.minimum(lo, np.minimum(r.min(axis=0), p.min(axis=0)))
        hi = np.maximum(hi, np.maximum(r.max(axis=0), p.max(axis=0)))
    mean_r = sum_r / n
    # pass 2: the reference's variance about its mean, the histograms
    dev = np.zeros(d)
    hist_r = np.zeros((d, bins))
    hist_p = np.zeros((d, bins))
    spread = hi > lo
    for s in _pieces(regions):
        r, p = ref[s], pred[s]
        dev += ((r - mean_r) ** 2).sum(axis=0)
        for k in np.flatnonzero(spread):
            hist_r[k] += np.histogram(r[:, k], bins=bins, range=(lo[k], hi[k]))[0]
            hist_p[k] += np.histogram(p[:, k], bins=bins, range=(lo[k], hi[k]))[0]
    per_axis = sq_err / n
    var = dev / n
    ok = var > 0
    kl = 0.0
    for k in np.flatnonzero(spread):
        pk = hist_r[k] / hist_r[k].sum() + smoothing
        qk = hist_p[k] / hist_p[k].sum() + smoothing
        pk, qk = pk / pk.sum(), qk / qk.sum()
        kl += float(np.sum(pk * np.log(pk / qk)) + np.sum(qk * np.log(qk / pk)))
    out = {"mse": float(per_axis.mean()),
           "normalised_mse": float(np.mean(per_axis[ok] / var[ok])) if ok.any()
           else float(per_axis.mean()),
           "symmetrised_kl": kl / d}
    for key, x in (("hf_share_reference", ref), ("hf_share_prediction", pred)):
        high, total = _welch_band_sums((x[s] for s in _pieces(regions)), n, fs, 5.0, 256)
        out[key] = high / total if total > 0 else 0.0
    return out


def evaluate(reference: np.ndarray, prediction: np.ndarray, vad: np.ndarray | None = None,
             fs: float = FRAME_RATE_HZ) -> dict[str, float]:
    """All metrics of the paper, restricted to speaking regions when ``vad`` is given.

    MSE, normalised MSE, KL and the >5 Hz shares are pooled over the selected frames; local
    CCA and SPARC are computed per speaking region (windows do not straddle a pause; without
    ``vad`` the whole input is one region): each region's value, averaged weighted by
    region length. Local CCA of a region is the mean over its 0.5 s windows of the first
    canonical correlation (:func:`local_cca`), local Pearson the mean over the same windows
    of the per-axis Pearson correlations (:func:`local_pearson`). SPARC of a
    region is :func:`windowed_sparc`: a region up to ``SPARC_WINDOW_S`` long is measured
    whole (the paper's per-region SPARC), a longer one (and a long input without ``vad``) as
    the mean over its 5 s windows; it is reported as an absolute value (as the paper reports
    it) for reference and prediction.

    Memory stays bounded: no copy of the selected frames is made and every figure is reduced
    window by window or chunk by chunk (see the module docstring).
    """
    ref, pred = _pair(reference, prediction)
    regions = [slice(0, len(ref))] if vad is None else speaking_regions(vad[:len(ref)], 2)
    if not regions:
        raise ValueError("the voice-activity mask has no speaking region")
    weights = np.array([r.stop - r.start for r in regions], dtype=float)

    def weighted(fn) -> float:
        return float(np.average([fn(r) for r in regions], weights=weights))

    pooled = _pooled(ref, pred, regions, fs)
    return {
        "frames": int(weights.sum()),
        "mse": pooled["mse"],
        "normalised_mse": pooled["normalised_mse"],
        "local_cca": weighted(lambda r: local_cca(ref[r], pred[r])),
        "local_pearson": weighted(lambda r: local_pearson(ref[r], pred[r])),
        "symmetrised_kl": pooled["symmetrised_kl"],
        "sparc_reference": weighted(lambda r: abs(windowed_sparc(ref[r], fs))),
        "sparc_prediction": weighted(lambda r: abs(windowed_sparc(pred[r], fs))),
        "hf_share_reference": pooled["hf_share_reference"],
        "hf_share_prediction": pooled["hf_share_prediction"],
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

