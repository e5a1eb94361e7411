"""Corpus loaders: the synthesised corpus and the corpora users bring.

Folder layout (models/README.md documents it for users)::

    CORPUS/corpus.json            optional: {"splits": {"train": [..], "val": [..], "test": [..]}}
    CORPUS/<speaker>/<utt>.wav    speech, any rate / channel count (converted to 16 kHz mono);
                  or .flac, .ogg, .opus, .mp3 (read as the runtime reads audio files)
    CORPUS/<speaker>/<utt>.csv           motion CSV (time,rx,ry,rz), radians
                  or <utt>.bvh           BVH with a head or neck joint (read with bvhio)
                  or <utt>.openface.csv  OpenFace 2 CSV (pose_Rx, pose_Ry, pose_Rz)
    CORPUS/<speaker>/<utt>.vad.csv  optional voice activity "time,speaking" (0/1)

Every file is checked on its own. A bad one (missing WAV, unreadable file, NaN motion,
durations that differ by more than :data:`MAX_DURATION_MISMATCH_S`) becomes a
:class:`Problem` naming the file and the reason, and loading goes on without it; only when
nothing usable is left does loading stop with an :class:`~headsync.core.errors.InputError`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from headsync.controller.audio.ingest import AUDIO_SUFFIXES, read_audio, read_conditioned
from headsync.core.errors import InputError
from headsync.core.rates import FRAME_RATE_HZ, HOP_SAMPLES, SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

MAX_DURATION_MISMATCH_S = 1.0  # motion and audio longer than this apart: not the same take
MIN_FRAMES = 10  # shorter recordings carry nothing to learn from
AUGMENTED_TAG = "+aug"  # augmented copies are named <utt>+aug1, <utt>+aug2, ...


@dataclass(frozen=True)
class Problem:
    """A corpus file that was left out, and why."""

    path: str
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass
class Recording:
    """One utterance: 16 kHz mono audio with its 100 Hz head rotation (n, 3) in radians.

    ``audio`` is as read (downmixed, resampled), not yet conditioned: the features do that.
    """

    speaker: str
    name: str
    audio: np.ndarray
    motion: np.ndarray
    vad: np.ndarray | None
    source: str  # "csv", "bvh" or "openface"
    path: str


@dataclass
class RawCorpus:
    """What a corpus folder held: usable recordings, speaker splits, skipped files."""

    root: str
    name: str
    recordings: list[Recording]
    splits: dict[str, list[str]]
    problems: list[Problem] = field(default_factory=list)
    meta: dict = field(default_factory=dict)


# --- audio ----------------------------------------------------------------------------------


def read_wav(path: str | Path) -> np.ndarray:
    """The samples the models learn from for an audio file: 16 kHz mono float32, read and
    conditioned exactly as ``headsync predict`` and ``headsync run`` read a file
    (:func:`headsync.controller.audio.ingest.read_conditioned`).

    :func:`load_recording` keeps the audio unconditioned and
    :func:`headsync.models.training.data.featurise` conditions it before the MFCC; the
    conditioning is causal, so both give these samples on the frames that are kept.

    Raises:
        InputError: unreadable, truncated or empty file (the message names it).
    """
    return read_conditioned(path)


def _read_utterance_audio(path: Path) -> np.ndarray:
    """An utterance's audio as 16 kHz mono float32 (any format the ingest reads), not yet
    conditioned. The conversion line is logged at debug level: a corpus holds hundreds of
    files."""
    return read_audio(path, log_level=logging.DEBUG)[0]


def find_audio(folder: Path, name: str) -> Path | None:
    """The audio file of utterance ``name`` in ``folder`` (``.wav`` first), or None."""
    for suffix in AUDIO_SUFFIXES:
        p = folder / (name + suffix)
        if p.exists():
            return p
    return None


# --- motion ---------------------------------------------------------------------------------

_HEAD_NAMES = ("head",)
_NECK_NAMES = ("neck",)


def _joint_chain(root) -> list:
    """The BVH joints whose rotations make up the head's rotation relative to the torso.

    The head joint (name containing "head"), preceded by its ancestors whose names contain
    "neck", so that a Neck -> Head chain composes both; a file with only a neck joint uses
    the neck.
    """
    parents: dict[int, object] = {}
    order = []
    stack = [root]
    while stack:
        joint = stack.pop()
        order.append(joint)
        for child in joint.Children:
            parents[id(child)] = joint
            stack.append(child)

    def named(j, words: tuple[str, ...]) -> bool:
        return any(w in j.Name.lower() for w in words)

    heads = [j for j in order if named(j, _HEAD_NAMES) and "end" not in j.Name.lower()]
    if heads:
        # the head closest to the root ("Head" rather than "HeadTop_End"-like children)
        head = heads[0]
        chain = [head]
        p = parents.get(id(head))
        while p is not None and named(p, _NECK_NAMES):
            chain.insert(0, p)
            p = parents.get(id(p))
        return chain
    necks = [j for j in order if named(j, _NECK_NAMES)]
    if necks:
        return [necks[0]]
    names = ", ".join(j.Name for j in order)
    raise InputError(f"no head or neck joint (joints: {names})")


# bvhio's line reader loops forever at the end of the file (readline() keeps returning ""),
# so a truncated file, one with fewer frame lines than "Frames:" says, or any file that is not
# BVH would hang training. It parses a copy that ends in this token instead: whatever part of
# the parser reaches it raises a SyntaxError, which we report as a file that ends early.
_BVH_END = "__headsync_end_of_file__"


def _parse_bvh(path: Path, bvhio):
    """``bvhio.readAsBvh`` on ``path``, with every failure (never a hang) an InputError."""
    import os
    import tempfile

    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable BVH ({exc})") from None
    first = text.split(None, 1)[0] if text.strip() else ""
    if first != "HIERARCHY":
        raise InputError(f"{path}: not a BVH file (it must start with HIERARCHY, "
                         f"starts with {first[:20]!r})")
    fd, tmp = tempfile.mkstemp(suffix=".bvh", prefix="headsync-")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text + f"\n{_BVH_END}\n")
        return bvhio.readAsBvh(tmp)
    except (SyntaxError, ValueError, IndexError, TypeError, AttributeError) as exc:
        info = exc.args[1] if len(exc.args) > 1 and isinstance(exc.args[1], tuple) else None
        if info and len(info) > 3 and str(info[3]).strip() == _BVH_END:
            raise InputError(f"{path}: unreadable BVH (the file ends early: truncated, or "
                             "fewer frame lines than 'Frames:' says)") from None
        msg = exc.args[0] if isinstance(exc, SyntaxError) and exc.args else exc
        line = f" (line {info[1]})" if info and len(info) > 1 else ""
        raise InputError(f"{path}: unreadable BVH ({type(exc).__name__}: {msg}{line})"
                         ) from None
    finally:
        os.unlink(tmp)


def read_bvh_head(path: str | Path) -> np.ndarray:
    """Head rotation from a BVH file as (n, 3) rotation vectors at 100 Hz.

    The rotation is the composition of the local rotations of the neck joints and the head
    joint (head relative to the upper body), so walking or turning the whole body does not
    count as head motion. BVH is Y-up with the face along +Z, the same axes as headsync's
    head frame (x lateral = pitch, y vertical = yaw, z frontal = roll).

    Raises:
        InputError: unreadable file, no head/neck joint, no frames, NaN values.
    """
    import bvhio

    from headsync.controller.motion_io import resample_to_frame_rate

    path = Path(path)
    container = _parse_bvh(path, bvhio)
    try:
        chain = _joint_chain(container.Root)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    n = min(len(j.Keyframes) for j in chain)
    if n == 0:
        raise InputError(f"{path}: BVH has no frames")
    if not container.FrameTime or container.FrameTime <= 0:
        raise InputError(f"{path}: invalid Frame Time {container.FrameTime}")
    rot = None
    for joint in chain:
        q = np.array([[k.Rotation.x, k.Rotation.y, k.Rotation.z, k.Rotation.w]
                      for k in joint.Keyframes[:n]], dtype=float)
        if not np.all(np.isfinite(q)):
            raise InputError(f"{path}: joint {joint.Name} has NaN or inf rotations")
        r = Rotation.from_quat(q)
        rot = r if rot is None else rot * r
    if rot is None:
        raise InputError(f"{path}: no head/neck joint to take the rotation from")
    rotvec = rot.as_rotvec()
    log.debug("%s: head from joints %s, %d frames at %.4g Hz", path,
              "->".join(j.Name for j in chain), n, 1.0 / container.FrameTime)
    return resample_to_frame_rate(rotvec, 1.0 / container.FrameTime)


def read_vad_csv(path: str | Path) -> np.ndarray:
    """Voice activity ``time,speaking`` at 100 Hz as a bool array."""
    path = Path(path)
    values = []
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or "speaking" not in header:
            raise InputError(f"{path}:1: expected header time,speaking")
        k = header.index("speaking")
        for row in reader:
            if not row:
                continue
            try:
                values.append(float(row[k]) > 0.5)
            except (ValueError, IndexError):
                raise InputError(f"{path}:{reader.line_num}: bad speaking value") from None
    return np.asarray(values, dtype=bool)


def energy_vad(log_energy_db: np.ndarray, floor_db: float = -35.0,
               hangover: int = 20) -> np.ndarray:
    """Voice activity from per-frame log energy, for corpora without a ``.vad.csv``.

    A frame speaks when its energy is within ``-floor_db`` dB of the file's 95th percentile;
    gaps shorter than ``hangover`` frames (200 ms) are closed so syllable dips do not split
    a phrase.
    """
    e = np.asarray(log_energy_db, dtype=float)
    if e.size == 0:
        return np.zeros(0, dtype=bool)
    speaking = e > np.percentile(e, 95) + floor_db
    idx = np.flatnonzero(speaking)
    if idx.size > 1:
        gaps = np.flatnonzero(np.diff(idx) <= hangover)
        for g in gaps:
            speaking[idx[g]:idx[g + 1]] = True
    return speaking


# --- discovery ------------------------------------------------------------------------------


def _split_name(path: Path) -> tuple[str, str | None]:
    """(utterance name, kind) of a corpus file; kind None for files that are not motion."""
    name = path.name
    for suffix, kind in ((".openface.csv", "openface"), (".vad.csv", None), (".csv", "csv"),
                         (".bvh", "bvh")):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)], kind
    return path.stem, None


def _read_motion(path: Path, kind: str) -> np.ndarray:
    from headsync.controller.motion_io import read_motion_csv, read_openface_csv

    if kind == "csv":
        return read_motion_csv(path)
    if kind == "openface":
        return read_openface_csv(path)
    return read_bvh_head(path)


def _speaker_dirs(root: Path) -> list[tuple[str, Path]]:
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    out = [(d.name, d) for d in dirs]
    # files directly in the corpus folder form one speaker named after the folder
    if any(_split_name(p)[1] for p in root.iterdir() if p.is_file()):
        out.insert(0, (root.name, root))
    return out


def load_recording(speaker: str, motion_path: Path, kind: str) -> Recording:
    """Load and check one utterance (its motion file, WAV and optional VAD).

    Raises:
        InputError: the reason this utterance cannot be used.
    """
    name = _split_name(motion_path)[0]
    wav = find_audio(motion_path.parent, name)
    if wav is None:
        others = ", ".join(s for s in AUDIO_SUFFIXES if s != ".wav")
        raise InputError(f"missing WAV {name}.wav (or {others}) for motion file "
                         f"{motion_path.name}")
    motion = _read_motion(motion_path, kind)
    if not np.all(np.isfinite(motion)):
        raise InputError("motion contains NaN or inf")
    audio = _read_utterance_audio(wav)
    motion_s = len(motion) / FRAME_RATE_HZ
    audio_s = len(audio) / SAMPLE_RATE_HZ
    if abs(motion_s - audio_s) > MAX_DURATION_MISMATCH_S:
        raise InputError(f"durations differ: motion {motion_s:.2f} s, audio {wav.name} "
                         f"{audio_s:.2f} s (more than {MAX_DURATION_MISMATCH_S:g} s apart)")
    n = min(len(motion), 1 + len(audio) // HOP_SAMPLES)
    if n < MIN_FRAMES:
        raise InputError(f"only {n} frames ({n / FRAME_RATE_HZ:.2f} s); too short to use")
    vad = None
    vad_path = motion_path.with_name(name + ".vad.csv")
    if vad_path.exists():
        vad = read_vad_csv(vad_path)
        if len(vad) < n:  # a short VAD track: pad with "not speaking", never invent speech
            vad = np.concatenate([vad, np.zeros(n - len(vad), dtype=bool)])
        vad = vad[:n]
    audio = audio[: n * HOP_SAMPLES]  # MFCC frames beyond n are trimmed by the data layer
    return Recording(speaker=speaker, name=name, audio=audio,
                     motion=np.asarray(motion[:n], dtype=np.float64), vad=vad, source=kind,
                     path=str(motion_path))


def auto_splits(speakers: list[str], recordings: list[Recording]) -> dict[str, list[str]]:
    """Speaker-disjoint train/val/test splits for a corpus that does not give them.

    With three or more speakers: about 15 % of the speakers (at least one) each for
    validation and test, the rest for training, in sorted order so the split is
    reproducible. With fewer speakers a speaker-disjoint split is impossible; then the
    utterances are split instead (names ``speaker/utterance``) and a warning says so.
    """
    speakers = sorted(speakers)
    if len(speakers) >= 3:
        k = max(1, round(0.15 * len(speakers)))
        return {"train": speakers[: len(speakers) - 2 * k],
                "val": speakers[len(speakers) - 2 * k: len(speakers) - k],
                "test": speakers[len(speakers) - k:]}
    names = sorted(f"{r.speaker}/{r.name}" for r in recordings)
    if len(names) < 3:
        raise InputError(f"need at least 3 speakers or 3 utterances for train/val/test, "
                         f"found {len(speakers)} speaker(s) with {len(names)} utterance(s)")
    log.warning("only %d speaker(s): splitting by utterance, so validation and test are "
                "not speaker-independent", len(speakers))
    k = max(1, round(0.15 * len(names)))
    return {"train": names[: len(names) - 2 * k], "val": names[len(names) - 2 * k:
            len(names) - k], "test": names[len(names) - k:]}


def load_corpus(root: str | Path, progress: bool = False) -> RawCorpus:
    """Load every usable utterance under ``root`` (layout in the module docstring).

    Bad files are logged and collected in ``problems``; they never stop the others.

    Raises:
        InputError: the folder does not exist or nothing usable is left (the message lists
            the first problems).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: corpus folder not found")
    meta: dict = {}
    meta_path = root / "corpus.json"
    problems: list[Problem] = []
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if not isinstance(meta, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8 text
            problems.append(Problem(str(meta_path), f"unreadable corpus.json ({exc}); "
                                    "using automatic splits"))
            meta = {}
    items: list[tuple[str, Path, str]] = []
    for speaker, folder in _speaker_dirs(root):
        files = sorted(p for p in folder.iterdir() if p.is_file())
        motion_names = set()
        for p in files:
            name, kind = _split_name(p)
            if kind is not None:
                if name in motion_names:
                    problems.append(Problem(str(p), f"second motion file for utterance "
                                            f"{name!r}; using the first"))
                    continue
                motion_names.add(name)
                items.append((speaker, p, kind))
        for p in files:
            if p.suffix.lower() in AUDIO_SUFFIXES and p.stem not in motion_names:
                problems.append(Problem(str(p), f"{AUDIO_SUFFIXES[p.suffix.lower()]} without "
                                        "a motion file (.csv, .bvh or .openface.csv)"))
    recordings: list[Recording] = []
    iterator = items
    if progress:
        from tqdm import tqdm

        iterator = tqdm(items, desc="loading corpus", unit="file", leave=False)
    for speaker, path, kind in iterator:
        try:
            recordings.append(load_recording(speaker, path, kind))
        except InputError as exc:
            reason = str(exc)
            if reason.startswith(str(path)):  # readers name the file already
                reason = reason[len(str(path)):]
                m = re.match(r":(\d+): ", reason)  # "FILE:LINE: why" -> "line LINE: why"
                reason = f"line {m.group(1)}: {reason[m.end():]}" if m else \
                    reason.lstrip(": ")
            problems.append(Problem(str(path), reason))
    for problem in problems:
        log.warning("skipping %s", problem)
    if not recordings:
        listed = "; ".join(str(p) for p in problems[:5]) or "no motion files found"
        raise InputError(f"{root}: no usable recordings ({listed})")
    speakers = sorted({r.speaker for r in recordings})
    splits = _splits_from_meta(meta, speakers, recordings) or auto_splits(speakers, recordings)
    return RawCorpus(root=str(root), name=str(meta.get("name", root.name)),
                     recordings=recordings, splits=splits, problems=problems, meta=meta)


def _splits_from_meta(meta: dict, speakers: list[str], recordings: list[Recording]
                      ) -> dict[str, list[str]] | None:
    splits = meta.get("splits") if isinstance(meta, dict) else None
    if not isinstance(splits, dict) or not all(k in splits for k in ("train", "val", "test")):
        return None
    present = set(speakers) | {f"{r.speaker}/{r.name}" for r in recordings}
    out = {k: [s for s in splits[k] if s in present] for k in ("train", "val", "test")}
    if not all(out.values()):
        log.warning("corpus.json splits leave a split empty after skipping bad files; "
                    "using automatic splits")
        return None
    return out


# --- augmentation -----------------------------------------------------------------------------


def clean_vad(rec: Recording) -> np.ndarray:
    """The recording's voice activity: its ``.vad.csv``, or :func:`energy_vad` of its audio.

    The energy is taken on the conditioned audio with the default features, as
    ``data.featurise`` takes it, so a recording without a ``.vad.csv`` gets the same voice
    activity here as it would there.
    """
    if rec.vad is not None:
        return np.asarray(rec.vad, dtype=bool)
    from headsync.controller.audio.conditioning import condition
    from headsync.controller.features import log_energy

    audio, _ = condition(rec.audio, name=rec.path)
    vad = energy_vad(log_energy(audio)[:len(rec.motion)])
    return np.concatenate([vad, np.zeros(max(0, len(rec.motion) - len(vad)), dtype=bool)])


def augmented_copies(rec: Recording, n: int, seed: int) -> list[Recording]:
    """``n`` copies of ``rec`` with augmented audio and the clean recording's motion and VAD.

    The audio of copy ``k`` goes through :func:`headsync.models.training.augment.augment`
    (noise, reverberation, microphone colouring, level, MP3) with a generator seeded by
    (``seed``, the recording's ``speaker/name``, ``k``), so a copy does not depend on which
    other recordings are augmented or in what order. The head motion is the clean one (the
    same speech, the same head), and so is the voice activity: noise in the pauses must not
    turn them into speech (:func:`clean_vad`). Copies are named ``<name>+aug<k>``.

    Args:
        rec: a loaded recording (:func:`load_recording`).
        n: number of copies (0 gives none).
        seed: augmentation seed (the training seed, say).

    Returns:
        The copies, in order k = 1..n.
    """
    from headsync.models.training.augment import augment

    if n <= 0:
        return []
    vad = clean_vad(rec)
    key = zlib.crc32(f"{rec.speaker}/{rec.name}".encode())
    copies = []
    for k in range(1, n + 1):
        rng = np.random.default_rng(np.random.SeedSequence([seed, key, k]))
        copies.append(dataclasses.replace(
            rec, name=f"{rec.name}{AUGMENTED_TAG}{k}", vad=vad,
            audio=augment(rec.audio, SAMPLE_RATE_HZ, rng),
            path=f"{rec.path} (augmented copy {k})"))  # what the conditioning's notes name
    return copies


def augment_corpus(raw: RawCorpus, n: int, seed: int, split: str = "train") -> RawCorpus:
    """``raw`` with ``n`` augmented copies of every recording of ``split`` added.

    Copies join their original's split: a split that lists speakers takes them as they are;
    one that lists ``speaker/utterance`` keys gets the copies' keys added. The other splits
    are unchanged, so validation and test stay clean.

    Raises:
        InputError: ``split`` is not one of the corpus's splits.
    """
    if split not in raw.splits:
        raise InputError(f"no split {split!r} to augment (splits: {', '.join(raw.splits)})")
    members = set(raw.splits[split])
    chosen = [r for r in raw.recordings if r.speaker in members or
              f"{r.speaker}/{r.name}" in members]
    copies = [c for r in chosen for c in augmented_copies(r, n, seed)]
    splits = {k: list(v) for k, v in raw.splits.items()}
    splits[split] += [f"{c.speaker}/{c.name}" for c in copies if c.speaker not in members]
    log.info("augmentation: %d copies of %d %s recordings", len(copies), len(chosen), split)
    return dataclasses.replace(raw, recordings=[*raw.recordings, *copies], splits=splits)
