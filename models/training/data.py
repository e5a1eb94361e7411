"""Training data: per-utterance features, normalisation, and the two kinds of examples.

- Regressor pairs: the MFCC context of frame t (``past`` frames before it, ``future`` after,
  edge-padded at the utterance ends exactly as the runtime pads the stream) -> motion at t.
  Contexts are gathered on the fly from one padded array instead of being materialised
  (51 x 13 floats per frame would need ~0.7 GB for an hour of speech).
- Post-filter windows: ``window`` consecutive motion frames of one utterance (never
  straddling two), optionally with the regressor's prediction of the same frames beside them.

The audio conditioning and the MFCC code are the runtime's (controller.audio.conditioning,
controller.features): one implementation for both.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from headsync.controller.config import FeatureConfig
from headsync.core.errors import InputError
from headsync.models.training.loaders import RawCorpus, Recording, energy_vad

log = logging.getLogger(__name__)


@dataclass
class Utterance:
    """Features and motion of one utterance, frame-aligned at 100 Hz."""

    speaker: str
    name: str
    mfcc: np.ndarray  # (n, n_mfcc) float32
    loudness_db: np.ndarray  # (n,) float32, per-frame log energy
    motion: np.ndarray  # (n, 3) float64, radians, about the utterance's mean pose
    vad: np.ndarray  # (n,) bool; from .vad.csv or from the audio energy
    vad_source: str  # "file" or "energy"
    pose_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # removed mean pose
    # (n,) the regressor's 4th target: log1p of the head's 250 ms mean speed (deg/s)
    activity: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    @property
    def n(self) -> int:
        """Number of motion frames."""
        return len(self.motion)

    @property
    def key(self) -> str:
        """Unique id ``speaker/name``, as used in split lists."""
        return f"{self.speaker}/{self.name}"


@dataclass
class Dataset:
    """A corpus as features, with speaker splits and the files that were skipped."""

    name: str
    root: str
    utterances: list[Utterance]
    splits: dict[str, list[str]]
    problems: list
    features: FeatureConfig
    meta: dict = field(default_factory=dict)

    def split(self, which: str) -> list[Utterance]:
        """The utterances of split ``which`` (listed speakers or ``speaker/name`` keys)."""
        members = self.splits[which]
        return [u for u in self.utterances
                if u.speaker in members or u.key in members]

    def minutes(self, which: str | None = None) -> float:
        """Total duration in minutes of split ``which`` (all utterances if None)."""
        utts = self.utterances if which is None else self.split(which)
        return sum(u.n for u in utts) / 100.0 / 60.0


def featurise(rec: Recording, cfg: FeatureConfig) -> Utterance:
    """MFCC and loudness of one recording, trimmed to the motion's frame count.

    The audio is conditioned first exactly as the runtime conditions every source (NaN/inf
    -> 0, clip limit, the 3 Hz DC blocker; :func:`headsync.controller.audio.condition`), so
    the models learn from the features they will be served.
    """
    from headsync.controller.audio.conditioning import condition
    from headsync.controller.features import log_energy, mfcc
    from headsync.models.training.gestures import activity_target

    audio, _ = condition(rec.audio, name=rec.path)
    feats = mfcc(audio, cfg)
    energy = log_energy(audio, cfg)
    n = min(len(rec.motion), len(feats))
    vad = rec.vad[:n] if rec.vad is not None else energy_vad(energy[:n])
    motion = np.asarray(rec.motion[:n], dtype=np.float64)
    # The speaker's resting pose in a recording (several degrees, different per speaker and
    # session) cannot be heard in the speech, and a robot has its own neutral pose: models
    # learn and are scored on motion about each utterance's mean pose.
    offset = motion.mean(axis=0)
    return Utterance(speaker=rec.speaker, name=rec.name, mfcc=feats[:n].astype(np.float32),
                     loudness_db=energy[:n].astype(np.float32), motion=motion - offset,
                     pose_offset=offset, activity=activity_target(motion).astype(np.float32),
                     vad=np.asarray(vad, dtype=bool),
                     vad_source="file" if rec.vad is not None else "energy")


def build_dataset(raw: RawCorpus, cfg: FeatureConfig, progress: bool = False) -> Dataset:
    """Featurise every recording of a loaded corpus.

    Raises:
        InputError: a split ends up with no utterance (the message names the split).
    """
    recs = raw.recordings
    iterator = recs
    if progress:
        from tqdm import tqdm

        iterator = tqdm(recs, desc="MFCC", unit="utt", leave=False)
    utts = [featurise(r, cfg) for r in iterator]
    ds = Dataset(name=raw.name, root=raw.root, utterances=utts, splits=raw.splits,
                 problems=list(raw.problems), features=cfg, meta=raw.meta)
    for which in ("train", "val", "test"):
        if not ds.split(which):
            raise InputError(f"{raw.root}: split {which!r} has no usable utterance "
                             f"(members: {', '.join(raw.splits[which]) or 'none'})")
    return ds


@dataclass(frozen=True)
class Norm:
    """Per-dimension mean and standard deviation (the model card's ``*_norm``)."""

    mean: np.ndarray
    std: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Normalise ``x`` to zero mean and unit std (float32)."""
        return ((np.asarray(x) - self.mean) / self.std).astype(np.float32)

    def invert(self, y: np.ndarray) -> np.ndarray:
        """Undo :meth:`apply`: back to the original units (float64)."""
        return np.asarray(y, dtype=np.float64) * self.std + self.mean

    def to_json(self) -> dict:
        """The mean and std as a JSON-ready dict."""
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_json(cls, d: dict) -> Norm:
        """Inverse of :meth:`to_json`."""
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))


def fit_norm(arrays: list[np.ndarray], min_std: float = 1e-6) -> Norm:
    """Mean and std over the rows of all arrays (training split only)."""
    x = np.concatenate([np.asarray(a, dtype=np.float64) for a in arrays], axis=0)
    std = x.std(axis=0)
    return Norm(x.mean(axis=0), np.maximum(std, min_std))


class FrameTable:
    """Regressor examples: (MFCC context of frame t, motion at t) over a list of utterances.

    With ``activity_norm`` the targets have a 4th column, the normalised motion activity
    (``Utterance.activity``).

    The MFCC of every utterance is normalised and edge-padded by ``past`` / ``future`` frames
    (the first/last frame repeated, as at the runtime's stream start and end) and all are
    concatenated; frame t of utterance u has its context at rows ``base[u] + t ...
    base[u] + t + past + future`` of that array.
    """

    def __init__(self, utts: list[Utterance], past: int, future: int, mfcc_norm: Norm,
                 motion_norm: Norm, activity_norm: Norm | None = None) -> None:
        if not utts:
            raise ValueError("no utterances")
        self.past, self.future = past, future
        self.context = past + 1 + future
        self.n_mfcc = utts[0].mfcc.shape[1]
        padded, targets, starts, self.lengths = [], [], [], []
        offset = 0
        for u in utts:
            f = mfcc_norm.apply(u.mfcc)
            p = np.concatenate([np.repeat(f[:1], past, 0), f, np.repeat(f[-1:], future, 0)])
            padded.append(p)
            target = motion_norm.apply(u.motion)
            if activity_norm is not None:  # the 4th column: the motion activity
                target = np.concatenate([target, activity_norm.apply(u.activity[:, None])], 1)
            targets.append(target)
            starts.append(offset + np.arange(u.n))
            self.lengths.append(u.n)
            offset += len(p)
        self.features = np.concatenate(padded).astype(np.float32)
        self.targets = np.concatenate(targets).astype(np.float32)
        self.starts = np.concatenate(starts)
        self._offsets = np.arange(self.context)

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def input_dim(self) -> int:
        """Width of one regressor input: context frames times MFCC coefficients."""
        return self.context * self.n_mfcc

    def inputs(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), context * n_mfcc) stacked contexts, frames in time order."""
        rows = self.starts[idx][:, None] + self._offsets[None, :]
        return self.features[rows].reshape(len(idx), -1)

    def batch(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Regressor inputs and normalised motion targets of the frames ``idx``."""
        return self.inputs(idx), self.targets[idx]

    def split_by_utterance(self, values: np.ndarray) -> list[np.ndarray]:
        """Cut per-frame values (len(self), ...) back into one array per utterance."""
        return np.split(values, np.cumsum(self.lengths)[:-1])


def stack_context(mfcc_normalised: np.ndarray, past: int, future: int) -> np.ndarray:
    """Edge-padded stacked contexts of a whole utterance: (n, (past+1+future) * n_mfcc)."""
    f = np.asarray(mfcc_normalised, dtype=np.float32)
    p = np.concatenate([np.repeat(f[:1], past, 0), f, np.repeat(f[-1:], future, 0)])
    ctx = past + 1 + future
    rows = np.arange(len(f))[:, None] + np.arange(ctx)[None, :]
    return p[rows].reshape(len(f), -1)


class WindowTable:
    """Post-filter examples: ``window``-frame windows of normalised motion.

    ``clean`` holds the ground truth of all utterances back to back; ``pred`` (optional) the
    regressor's prediction of the same frames. ``starts`` are every admissible window start
    (windows never cross an utterance boundary).
    """

    def __init__(self, motions: list[np.ndarray], norm: Norm, window: int = 50,
                 preds: list[np.ndarray] | None = None) -> None:
        self.window = window
        clean, pred, starts = [], [], []
        offset = 0
        for i, m in enumerate(motions):
            clean.append(norm.apply(m))
            if preds is not None:
                if len(preds[i]) != len(m):
                    raise ValueError("prediction and motion lengths differ")
                pred.append(norm.apply(preds[i]))
            if len(m) >= window:
                starts.append(offset + np.arange(len(m) - window + 1))
            offset += len(m)
        if not starts:
            raise InputError(f"no utterance is at least {window} frames long")
        self.clean = np.concatenate(clean).astype(np.float32)
        self.pred = np.concatenate(pred).astype(np.float32) if preds is not None else None
        self.starts = np.concatenate(starts)
        self._offsets = np.arange(window)

    def __len__(self) -> int:
        return len(self.starts)

    def rows(self, start_idx: np.ndarray) -> np.ndarray:
        """Row indices into ``clean``/``pred`` (len(start_idx), window) of the windows."""
        return self.starts[start_idx][:, None] + self._offsets[None, :]

    def clean_windows(self, start_idx: np.ndarray) -> np.ndarray:
        """Normalised ground-truth windows (len(start_idx), window, 3)."""
        return self.clean[self.rows(start_idx)]

    def pred_windows(self, start_idx: np.ndarray) -> np.ndarray:
        """Normalised regressor-prediction windows (len(start_idx), window, 3).

        Raises:
            ValueError: the table was built without regressor predictions.
        """
        if self.pred is None:
            raise ValueError("this table has no regressor predictions")
        return self.pred[self.rows(start_idx)]

    def grid(self, hop: int) -> np.ndarray:
        """Indices into ``starts`` of windows every ``hop`` frames (for fixed evaluation sets)."""
        return np.arange(0, len(self.starts), hop)
