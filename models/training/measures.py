"""Small measures shared by the test-split evaluation, the designs and the real-speech runs."""

from __future__ import annotations

from typing import Any

import numpy as np

from headsync.models.training.data import Utterance


def concat_with_breaks(utts: list[Utterance], arrays: list[np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate per-utterance arrays; VAD is cut at utterance starts so that no speaking
    region straddles two files."""
    vads = []
    for u in utts:
        v = u.vad.copy()
        v[0] = False
        vads.append(v)
    ref = np.concatenate([u.motion for u in utts])
    return ref, np.concatenate(arrays), np.concatenate(vads)


def speech_mask(vad: np.ndarray) -> np.ndarray:
    """The frames of the speaking regions ``metrics.evaluate`` (Tables 3-4) pools over."""
    from headsync.controller import metrics

    mask = np.zeros(len(vad), dtype=bool)
    for r in metrics.speaking_regions(vad, 2):
        mask[r] = True
    return mask


def speech_nmse(utts: list[Utterance], outputs: list[np.ndarray]) -> float:
    """nMSE pooled over the speaking regions, as ``metrics.evaluate`` (Tables 3-4) pools it."""
    from headsync.controller import metrics

    ref, pred, vad = concat_with_breaks(utts, outputs)
    mask = speech_mask(vad)
    return float(metrics.normalised_mse(ref[mask], pred[mask]))


def spread_in_speech(ref: np.ndarray, pred: np.ndarray, vad: np.ndarray) -> np.ndarray:
    """Per-axis spread of a prediction against the ground truth's, in speaking regions."""
    return pred[vad].std(axis=0) / np.maximum(ref[vad].std(axis=0), 1e-12)


def finite_median(values: list) -> float:
    """Median of the finite values (NaN if none: e.g. no clip had a pause)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else float("nan")


def nan_to_none(v: Any) -> Any:
    """NaN as None (JSON null), through dicts and lists."""
    if isinstance(v, dict):
        return {k: nan_to_none(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [nan_to_none(x) for x in v]
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v

