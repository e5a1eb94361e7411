"""Statistics of generated head motion against real head-motion statistics.

The reference (``models/reference/head_motion_stats.json``, path in ``REFERENCE_PATH``)
was computed from real recordings with the methods described in its
``methods`` field; :func:`motion_stats` applies the same methods to our motion:

- angle std per axis after removing each segment's mean,
- velocity (central differences) std, raw and after a zero-phase 4th-order 5 Hz Butterworth
  low-pass of the angles (``lowpass_5hz``, the figure to match: the reference's raw rates are
  mostly tracker jitter),
- Welch PSD (Hann, nperseg 256, 50 % overlap, constant detrend, every window weighted
  equally) and the fraction of angle power above 1, 2 and 5 Hz,
- cross-axis correlation of angles and of low-passed rates,
- speaking vs not speaking (low-passed rate std by voice activity).

The reference segments are 2-48 s long (median about 13 s), which bounds how much slow
drift their per-segment mean removal keeps; our files are 30-60 s, so angle spreads are
computed over consecutive segments of the reference's mean segment length (``segment_s``)
to compare like with like. The whole-file figure is reported beside it.

Angles are in degrees and rates in deg/s, as in the reference.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.signal import butter, sosfiltfilt, welch

from headsync.controller.motion_io import read_motion_csv
from headsync.core.errors import InputError
from headsync.core.rates import FRAME_RATE_HZ

log = logging.getLogger(__name__)

# shipped inside the repository (a copy of the project's shared reference data), so the
# comparison works on a fresh clone
REFERENCE_PATH = Path(__file__).resolve().parents[1] / "reference" / "head_motion_stats.json"
FS = float(FRAME_RATE_HZ)
AXES = ("x", "y", "z")
AXIS_NAMES = ("pitch", "yaw", "roll")
NPERSEG = 256
PSD_COMPARE_HZ = 3.0  # spectra are compared below this (the reliable part of the reference)


def _lowpass(angles: np.ndarray) -> np.ndarray:
    sos = butter(4, 5.0, fs=FS, output="sos")
    return sosfiltfilt(sos, angles, axis=0) if len(angles) > 27 else angles


def _velocity(angles: np.ndarray) -> np.ndarray:
    return np.gradient(angles, axis=0) * FS if len(angles) > 1 else np.zeros_like(angles)


def _split(x: np.ndarray, segment_s: float | None) -> list[np.ndarray]:
    """Consecutive pieces of ``segment_s`` (the last one joins its predecessor if short)."""
    if not segment_s:
        return [x]
    n = int(segment_s * FS)
    if len(x) < 2 * n:
        return [x]
    cuts = list(range(n, len(x) - n + 1, n))
    return np.split(x, cuts)


def _welch_sum(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Welch PSD of (n, 3) and its number of windows (for equal weighting of windows)."""
    if len(x) < NPERSEG:
        return np.zeros(NPERSEG // 2 + 1), np.zeros((NPERSEG // 2 + 1, 3)), 0
    f, p = welch(x, fs=FS, window="hann", nperseg=NPERSEG, noverlap=NPERSEG // 2,
                 detrend="constant", axis=0)
    count = 1 + (len(x) - NPERSEG) // (NPERSEG // 2)
    return f, p * count, count


def _band(f: np.ndarray, p: np.ndarray) -> dict:
    total = np.trapezoid(p[1:], f[1:], axis=0) if len(f) > 1 else np.zeros(3)
    out = {}
    for cut in (1, 2, 5):
        sel = f >= cut
        above = np.trapezoid(p[sel], f[sel], axis=0)
        out[f"fraction_above_{cut}hz"] = (above / np.maximum(total, 1e-30)).tolist()
    sel = f >= 5
    out["rms_above_5hz_deg"] = np.sqrt(np.trapezoid(p[sel], f[sel], axis=0)).tolist()
    return out


def motion_stats(motions: list[np.ndarray], vads: list[np.ndarray] | None = None,
                 segment_s: float | None = None) -> dict:
    """Reference-style statistics of a list of (n, 3) rotation-vector arrays in radians.

    Args:
        motions: one array per file, 100 Hz.
        vads: optional voice activity per file (bool per frame) for the speaking split.
        segment_s: remove the mean per piece of this length instead of per file.

    Returns:
        Dict with the reference's field names (degrees, deg/s).
    """
    if not motions:
        raise InputError("no motion to compute statistics of")
    pieces, vad_pieces = [], []
    for i, m in enumerate(motions):
        deg = np.rad2deg(np.asarray(m, dtype=float))
        v = None if vads is None else np.asarray(vads[i], dtype=bool)[:len(deg)]
        for j, piece in enumerate(_split(deg, segment_s)):
            pieces.append(piece)
            if v is not None:
                start = sum(len(p) for p in _split(deg, segment_s)[:j])
                vad_pieces.append(v[start:start + len(piece)])
    centred = np.concatenate([p - p.mean(axis=0) for p in pieces])
    vel = np.concatenate([_velocity(p) for p in pieces])
    low = [_lowpass(p) for p in pieces]
    vel_lp = np.concatenate([_velocity(p) for p in low])
    f = None
    psd_sum = np.zeros((NPERSEG // 2 + 1, 3))
    vpsd_sum = np.zeros_like(psd_sum)
    windows = 0
    for p in pieces:
        ff, ps, c = _welch_sum(p)
        _, vs, _ = _welch_sum(_velocity(p))
        if c:
            f = ff
            psd_sum += ps
            vpsd_sum += vs
            windows += c
    if f is None:
        f = np.fft.rfftfreq(NPERSEG, 1 / FS)
    psd = psd_sum / max(windows, 1)
    vpsd = vpsd_sum / max(windows, 1)
    keep = f <= 12.5 + 1e-9
    pct = (5, 25, 50, 75, 95, 99)
    stats = {
        "n_samples": len(centred),
        "duration_s": round(len(centred) / FS, 2),
        "segments": len(pieces),
        "angle_std_deg": centred.std(axis=0).tolist(),
        "velocity_std_deg_s": vel.std(axis=0).tolist(),
        "angle_corr": np.corrcoef(centred.T).tolist(),
        "velocity_corr": np.corrcoef(vel.T).tolist(),
        "lowpass_5hz": {
            "velocity_std_deg_s": vel_lp.std(axis=0).tolist(),
            "abs_velocity_percentiles_deg_s": {
                str(q): np.percentile(np.abs(vel_lp), q, axis=0).tolist() for q in pct},
            "velocity_corr": np.corrcoef(vel_lp.T).tolist(),
        },
        "angular_speed_lowpass_5hz": {
            "mean_deg_s": float(np.linalg.norm(vel_lp, axis=1).mean()),
            "percentiles_deg_s": {str(q): float(np.percentile(np.linalg.norm(vel_lp, axis=1), q))
                                  for q in pct},
        },
        "psd": {"freq_hz": f[keep].tolist(),
                "angle_psd_deg2_per_hz": {a: psd[keep, k].tolist() for k, a in enumerate(AXES)},
                "velocity_psd_deg2_s2_per_hz": {a: vpsd[keep, k].tolist()
                                                for k, a in enumerate(AXES)}},
        "angle_band": _band(f, psd),
    }
    if vad_pieces:
        vad = np.concatenate(vad_pieces)
        split: dict[str, Any] = {"fraction_speaking": float(vad.mean())}
        for label, mask in (("speaking", vad), ("not_speaking", ~vad)):
            if mask.sum() > 1:
                split[label] = {
                    "angle_std_deg": centred[mask].std(axis=0).tolist(),
                    "lowpass_5hz": {"velocity_std_deg_s": vel_lp[mask].std(axis=0).tolist()},
                }
        stats["by_voice_activity"] = split
    return stats


# what compare_to_reference reads of the pooled real statistics
REFERENCE_KEYS = ("angle_std_deg", "velocity_std_deg_s", "lowpass_5hz", "angle_band",
                  "angle_corr", "psd")


def load_reference(path: str | Path = REFERENCE_PATH) -> dict:
    """The real head-motion statistics (JSON).

    Raises:
        InputError: the file is missing or not JSON.
    """
    path = Path(path)
    try:
        reference = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: reference statistics not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text, so not a reference statistics JSON") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    sources = reference.get("sources") if isinstance(reference, dict) else None
    pooled = sources.get("pooled") if isinstance(sources, dict) else None
    rotvec = pooled.get("rotvec") if isinstance(pooled, dict) else None
    missing = [k for k in REFERENCE_KEYS if not isinstance(rotvec, dict) or k not in rotvec]
    if missing:
        raise InputError(f"{path}: not a reference statistics file: sources.pooled.rotvec "
                         f"lacks {', '.join(missing)} (see models/reference/README.md)")
    return reference


def load_corpus_motion(corpus_dir: str | Path, speakers: list[str] | None = None
                       ) -> tuple[list[np.ndarray], list[np.ndarray | None], list[str]]:
    """Motion and voice activity of every file of a corpus (optionally some speakers).

    Returns:
        (motions, vads, names); a vad is None where the corpus has no ``.vad.csv``.
    """
    from headsync.models.corpus.generate import read_vad_csv

    root = Path(corpus_dir)
    if not root.is_dir():
        raise InputError(f"{root}: corpus folder not found")
    motions, vads, names = [], [], []
    for csv in sorted(root.glob("*/*.csv")):
        if csv.name.endswith(".vad.csv") or csv.name.endswith(".openface.csv"):
            continue
        if speakers is not None and csv.parent.name not in speakers:
            continue
        motions.append(read_motion_csv(csv))
        vad_path = csv.with_name(csv.name[:-4] + ".vad.csv")
        vads.append(read_vad_csv(vad_path) if vad_path.exists() else None)
        names.append(f"{csv.parent.name}/{csv.stem}")
    if not motions:
        raise InputError(f"{root}: no motion CSVs (<speaker>/<utt>.csv) found")
    return motions, vads, names


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b else float("nan")


def _ref_segment_s(reference: dict) -> float:
    segs = reference.get("segments") or []
    durations = [s["duration_s"] for s in segs if "duration_s" in s]
    return float(np.mean(durations)) if durations else 15.0


def compare_to_reference(corpus_dir: str | Path, reference_path: str | Path = REFERENCE_PATH,
                         speakers: list[str] | None = None) -> dict:
    """Compare a corpus's motion statistics with the real reference (pooled, rotvec).

    Args:
        corpus_dir: corpus folder (the layout of models/README.md).
        reference_path: the reference statistics JSON.
        speakers: restrict to these speakers (default: all).

    Returns:
        Dict with ``rows`` (metric, axis, generated, reference, ratio), ``psd_below_3hz``
        (per-bin normalised shapes and ratios), the generated ``stats`` (mean per segment and
        per file) and the settings used.
    """
    reference = load_reference(reference_path)
    ref = reference["sources"]["pooled"]["rotvec"]
    ref_va = reference.get("openface_interviews_by_voice_activity", {})
    motions, vads, names = load_corpus_motion(corpus_dir, speakers)
    known_vads = [v for v in vads if v is not None]
    have_vad = len(known_vads) == len(vads)
    segment_s = _ref_segment_s(reference)
    gen = motion_stats(motions, known_vads if have_vad else None, segment_s=segment_s)
    gen_file = motion_stats(motions, None, segment_s=None)
    rows: list[dict] = []

    def add(metric: str, values: list[float], refs: list[float], note: str = "") -> None:
        for k, axis in enumerate(AXIS_NAMES):
            rows.append({"metric": metric, "axis": axis, "generated": float(values[k]),
                         "reference": float(refs[k]),
                         "ratio": _ratio(values[k], refs[k]), "note": note})

    add("angle std (deg)", gen["angle_std_deg"], ref["angle_std_deg"],
        f"mean removed per {segment_s:.1f} s segment")
    add("angle std, per-file mean (deg)", gen_file["angle_std_deg"], ref["angle_std_deg"],
        "our files are 30-60 s")
    add("velocity std, 5 Hz low-pass (deg/s)", gen["lowpass_5hz"]["velocity_std_deg_s"],
        ref["lowpass_5hz"]["velocity_std_deg_s"])
    add("|velocity| median, 5 Hz low-pass (deg/s)",
        gen["lowpass_5hz"]["abs_velocity_percentiles_deg_s"]["50"],
        ref["lowpass_5hz"]["abs_velocity_percentiles_deg_s"]["50"])
    add("|velocity| p95, 5 Hz low-pass (deg/s)",
        gen["lowpass_5hz"]["abs_velocity_percentiles_deg_s"]["95"],
        ref["lowpass_5hz"]["abs_velocity_percentiles_deg_s"]["95"])
    for cut in (1, 2, 5):
        key = f"fraction_above_{cut}hz"
        add(f"angle power above {cut} Hz (fraction)", gen["angle_band"][key],
            ref["angle_band"][key], "reference >5 Hz is mostly tracker jitter" if cut == 5 else "")
    add("velocity std, raw (deg/s)", gen["velocity_std_deg_s"], ref["velocity_std_deg_s"],
        "reference raw rates are mostly tracker jitter: not a target")
    pairs = ((0, 1), (0, 2), (1, 2))
    pair_names = ("pitch-yaw", "pitch-roll", "yaw-roll")
    for label, g_mat, r_mat in (
            ("angle corr", gen["angle_corr"], ref["angle_corr"]),
            ("velocity corr, 5 Hz low-pass", gen["lowpass_5hz"]["velocity_corr"],
             ref["lowpass_5hz"]["velocity_corr"])):
        for (i, j), pn in zip(pairs, pair_names, strict=True):
            rows.append({"metric": label, "axis": pn, "generated": float(g_mat[i][j]),
                         "reference": float(r_mat[i][j]), "ratio": float("nan"),
                         "note": "difference " + f"{g_mat[i][j] - r_mat[i][j]:+.2f}"})
    if have_vad and "speaking" in ref_va and "by_voice_activity" in gen:
        gva = gen["by_voice_activity"]
        rs = ref_va["speaking"]["rotvec"]["lowpass_5hz"]["velocity_std_deg_s"]
        rn = ref_va["not_speaking"]["rotvec"]["lowpass_5hz"]["velocity_std_deg_s"]
        if "speaking" in gva and "not_speaking" in gva:
            gs = gva["speaking"]["lowpass_5hz"]["velocity_std_deg_s"]
            gn = gva["not_speaking"]["lowpass_5hz"]["velocity_std_deg_s"]
            add("velocity std speaking, 5 Hz low-pass (deg/s)", gs, rs, "interviews")
            add("velocity std not speaking, 5 Hz low-pass (deg/s)", gn, rn, "interviews")
            add("not speaking / speaking velocity std", [gn[k] / gs[k] for k in range(3)],
                [rn[k] / rs[k] for k in range(3)], "activity lower in pauses")
        rows.append({"metric": "fraction of time speaking", "axis": "-",
                     "generated": gva["fraction_speaking"],
                     "reference": float(ref_va.get("fraction_speaking", float("nan"))),
                     "ratio": _ratio(gva["fraction_speaking"],
                                     float(ref_va.get("fraction_speaking", float("nan")))),
                     "note": ""})

    # PSD shape below 3 Hz: absolute ratios per bin and shapes normalised to unit power.
    f_gen = np.asarray(gen["psd"]["freq_hz"])
    f_ref = np.asarray(ref["psd"]["freq_hz"])
    psd_rows = []
    for k, a in enumerate(AXES):
        g = np.asarray(gen["psd"]["angle_psd_deg2_per_hz"][a])
        r = np.asarray(ref["psd"]["angle_psd_deg2_per_hz"][a])
        sel_g = (f_gen > 0) & (f_gen <= PSD_COMPARE_HZ)
        sel_r = (f_ref > 0) & (f_ref <= PSD_COMPARE_HZ)
        g_sel, r_sel = g[sel_g], np.interp(f_gen[sel_g], f_ref[sel_r], r[sel_r])
        ratio = g_sel / np.maximum(r_sel, 1e-30)
        shape_ratio = (g_sel / g_sel.sum()) / np.maximum(r_sel / r_sel.sum(), 1e-30)
        psd_rows.append({"axis": AXIS_NAMES[k], "freq_hz": f_gen[sel_g].tolist(),
                         "generated": g_sel.tolist(), "reference": r_sel.tolist(),
                         "ratio": ratio.tolist(), "shape_ratio": shape_ratio.tolist(),
                         "log10_shape_rms": float(np.sqrt(np.mean(np.log10(shape_ratio) ** 2)))})
    return {"corpus": str(corpus_dir), "files": len(names),
            "minutes": sum(len(m) for m in motions) / FS / 60.0,
            "reference": str(reference_path), "reference_group": "pooled/rotvec",
            "segment_s": segment_s, "rows": rows, "psd_below_3hz": psd_rows,
            "stats": gen, "stats_per_file": gen_file}


def _fmt(v: float) -> str:
    if v != v:  # NaN
        return "-"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def format_comparison_markdown(result: dict) -> str:
    """A markdown report of :func:`compare_to_reference`'s result (tables, no figures)."""
    lines = [f"Corpus `{result['corpus']}`: {result['files']} files, "
             f"{result['minutes']:.1f} min of motion; reference: "
             f"{result['reference_group']} (real head motion, ~237 s). Ratio = generated / "
             "reference.", "",
             "| metric | axis | generated | reference | ratio | note |",
             "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['metric']} | {r['axis']} | {_fmt(r['generated'])} | "
                     f"{_fmt(r['reference'])} | {_fmt(r['ratio'])} | {r['note']} |")
    lines += ["", "Angle PSD below 3 Hz (deg²/Hz), generated / reference per bin:", ""]
    freqs = result["psd_below_3hz"][0]["freq_hz"]
    lines.append("| axis | " + " | ".join(f"{f:.2f} Hz" for f in freqs) +
                 " | shape error (rms log10) |")
    lines.append("|---|" + "---|" * (len(freqs) + 1))
    for p in result["psd_below_3hz"]:
        cells = [f"{g:.3g} / {r:.3g}" for g, r in zip(p["generated"], p["reference"],
                                                      strict=True)]
        lines.append(f"| {p['axis']} | " + " | ".join(cells) + f" | {p['log10_shape_rms']:.3f} |")
    return "\n".join(lines) + "\n"
