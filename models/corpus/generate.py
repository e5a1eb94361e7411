"""Generate a whole synthesised corpus in the layout of models/README.md, deterministic from a seed.

Every utterance is an independent task seeded by (corpus seed, speaker, utterance), so the
files do not depend on the number of worker processes or the order they finish in; the same
seed gives byte-identical files.

Layout::

    OUT/corpus.json            name, seed, generator, speakers (style), splits, files
    OUT/<spk>/<utt>.wav        16 kHz mono PCM16
    OUT/<spk>/<utt>.csv        motion CSV (time,rx,ry,rz) at 100 Hz, radians
    OUT/<spk>/<utt>.vad.csv    time,speaking (0/1) at 100 Hz
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import re
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from headsync.controller.motion_io import write_motion_csv
from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.files import write_text_atomically
from headsync.core.rates import FRAME_RATE_HZ, SAMPLE_RATE_HZ
from headsync.models.corpus import motion, prosody, synth
from headsync.models.corpus.speakers import (
    ESPEAK_NG,
    FESTIVAL,
    FLITE,
    SpeakerStyle,
    make_speakers,
    make_splits,
)

log = logging.getLogger(__name__)

GENERATOR_VERSION = "4.0"
UTT_SECONDS = (30.0, 60.0)  # file lengths, a little shorter than the paper's 5-minute files
MIN_UTT_S = 6.0


@dataclass(frozen=True)
class UtteranceTask:
    """One file to make: who, which, how long, where, from which seed."""

    speaker_index: int
    utt_index: int
    target_s: float
    style: SpeakerStyle
    out_dir: str
    seed: int

    @property
    def name(self) -> str:
        """File stem of the utterance, ``<speaker>_<index>``."""
        return f"{self.style.name}_{self.utt_index:03d}"


def plan(minutes: float, speakers: list[SpeakerStyle], seed: int, out_dir: str | Path
         ) -> list[UtteranceTask]:
    """Split ``minutes`` of audio evenly over speakers into files of 30-60 s.

    Each file is synthesised to at least its planned length, so the corpus holds at least
    ``minutes`` of audio in total.
    """
    per_speaker = minutes * 60.0 / len(speakers)
    tasks = []
    for i, style in enumerate(speakers):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 8001, i]))
        left, k = per_speaker, 0
        while left > 1e-6:
            dur = float(rng.uniform(*UTT_SECONDS))
            if left - dur < MIN_UTT_S:  # the remainder is too short for a file of its own
                dur = left
            tasks.append(UtteranceTask(i, k, dur, style, str(out_dir), seed))
            left -= dur
            k += 1
    return tasks


def make_utterance(task: UtteranceTask) -> dict:
    """Synthesise speech, measure its prosody, generate motion, write the three files.

    Returns:
        Per-file summary (speaker, utterance, duration, speech time, event counts).
    """
    ss = np.random.SeedSequence([task.seed, 8002, task.speaker_index, task.utt_index])
    speech_seed, motion_seed = ss.spawn(2)
    utt = synth.synth_utterance(task.style, task.target_s, np.random.default_rng(speech_seed))
    # Prosody is measured from the PCM16 audio exactly as it is stored.
    stored = synth.to_pcm16(utt.audio).astype(np.float32) / 32768.0
    pros = prosody.analyse(stored)
    rot = motion.generate_motion(pros, task.style, np.random.default_rng(motion_seed))
    folder = Path(task.out_dir) / task.style.name
    folder.mkdir(parents=True, exist_ok=True)
    synth.write_wav(folder / f"{task.name}.wav", utt.audio)
    write_motion_csv(folder / f"{task.name}.csv", rot)
    write_vad_csv(folder / f"{task.name}.vad.csv", utt.vad)
    return {"speaker": task.style.name, "utt": task.name, "duration_s": round(utt.duration_s, 4),
            "speech_s": round(float(utt.vad.sum()) / FRAME_RATE_HZ, 2),
            "phrases": len(utt.phrases), "accents": len(pros.accents),
            "nuclei": len(pros.nuclei)}


def write_vad_csv(path: str | Path, vad: np.ndarray) -> None:
    """Write a ``time,speaking`` voice-activity CSV at 100 Hz."""
    lines = ["time,speaking"]
    lines += [f"{k / FRAME_RATE_HZ:.2f},{int(v)}" for k, v in enumerate(vad)]
    Path(path).write_text("\n".join(lines) + "\n")


def read_vad_csv(path: str | Path) -> np.ndarray:
    """Read a ``time,speaking`` CSV as a bool array (one value per 100 Hz frame).

    Raises:
        InputError: missing file, wrong header or values other than 0/1.
    """
    path = Path(path)
    try:
        text = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    if not text or text[0].strip() != "time,speaking":
        raise InputError(f"{path}:1: expected header 'time,speaking'")
    values = []
    for line_no, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != 2 or parts[1].strip() not in ("0", "1"):
            raise InputError(f"{path}:{line_no}: expected 'time,0|1', got {line!r}")
        values.append(parts[1].strip() == "1")
    return np.asarray(values, dtype=bool)


def _version(cmd: list[str], name: str) -> str:
    """``name`` and the first version number ``cmd`` prints, or ``name missing``."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except FileNotFoundError:
        return f"{name} missing"
    m = re.search(r"(\d+\.\d+(\.\d+)?)", proc.stdout + proc.stderr)
    return f"{name} {m.group(1)}" if m else name


def engine_versions(engines: set[str]) -> str:
    """Versions of the speech engines a corpus uses, e.g. ``espeak-ng 1.51, flite 2.2``."""
    commands = {ESPEAK_NG: [synth.ESPEAK, "--version"], FLITE: [FLITE, "--version"],
                FESTIVAL: [FESTIVAL, "--version"]}
    return ", ".join(_version(commands[e], e) for e in sorted(engines))


def _require_engines(speakers: list[SpeakerStyle]) -> None:
    """Fail before any work when a speaker's engine is not installed.

    Raises:
        RuntimeFailure: naming the Debian packages to install.
    """
    missing = synth.missing_engines({s.engine for s in speakers})
    if missing:
        raise RuntimeFailure(f"the corpus speakers need speech engines that are not "
                             f"installed (Debian: apt-get install {' '.join(missing)})")


def _prepare_out(out: Path) -> None:
    """Create ``out``; clear a previous generated corpus there, refuse to clobber other data."""
    if out.exists() and any(out.iterdir()):
        if not (out / "corpus.json").exists():
            raise InputError(f"{out}: exists, is not empty and holds no corpus.json; "
                             "refusing to write a corpus into it")
        for child in out.iterdir():
            if child.is_dir() and re.fullmatch(r"spk\d+", child.name):
                shutil.rmtree(child)
        (out / "corpus.json").unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate_corpus(out: str | Path, minutes: float = 60.0, n_speakers: int = 12,
                    seed: int = 0, jobs: int = 2, name: str | None = None,
                    progress: Callable[[int, int], None] | None = None) -> dict:
    """Generate a corpus into ``out``.

    Args:
        out: output folder (created; a previous generated corpus in it is replaced).
        minutes: total audio to generate, at least this much.
        n_speakers: number of speakers (1..77; espeak-ng, flite and festival voices).
        seed: the corpus seed; same seed, same files.
        jobs: worker processes.
        name: corpus name in corpus.json (default: the folder name).
        progress: called with (done, total) after each file.

    Returns:
        Summary: minutes, speakers, files, speech minutes, seconds taken.

    Raises:
        InputError: bad arguments or an output folder that is not a generated corpus.
        RuntimeFailure: a speech engine the speakers need is not installed.
    """
    if minutes <= 0:
        raise InputError(f"--minutes must be > 0, got {minutes}")
    if not 1 <= n_speakers <= 77:
        raise InputError(f"--speakers must be in 1..77, got {n_speakers}")
    if jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {jobs}")
    speakers = make_speakers(n_speakers, seed)
    _require_engines(speakers)
    t0 = time.perf_counter()
    out = Path(out)
    _prepare_out(out)
    tasks = plan(minutes, speakers, seed, out)
    # Longest first, so the last task to finish is short and both workers stay busy.
    order = sorted(range(len(tasks)), key=lambda i: -tasks[i].target_s)
    results: list[dict | None] = [None] * len(tasks)
    done = 0
    if jobs == 1:
        for i in order:
            results[i] = make_utterance(tasks[i])
            done += 1
            if progress:
                progress(done, len(tasks))
    else:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(jobs) as pool:
            for i, res in zip(order, pool.imap(make_utterance, [tasks[i] for i in order]),
                              strict=True):
                results[i] = res
                done += 1
                if progress:
                    progress(done, len(tasks))
    files = [r for r in results if r is not None]
    total_s = sum(r["duration_s"] for r in files)
    meta = {
        "name": name or out.name,
        "seed": seed,
        "generator": f"headsync models.corpus {GENERATOR_VERSION} "
                     f"({engine_versions({sp.engine for sp in speakers})})",
        "sample_rate_hz": SAMPLE_RATE_HZ,
        "frame_rate_hz": FRAME_RATE_HZ,
        "minutes": round(total_s / 60.0, 3),
        "speakers": {s.name: s.to_dict() for s in speakers},
        "splits": make_splits([s.name for s in speakers]),
        "files": files,
    }
    write_text_atomically(out / "corpus.json", json.dumps(meta, indent=1) + "\n")
    elapsed = time.perf_counter() - t0
    log.info("corpus %s: %.1f min, %d speakers, %d files in %.1f s", out, total_s / 60,
             n_speakers, len(files), elapsed)
    return {"out": str(out), "minutes": total_s / 60.0, "speakers": n_speakers,
            "files": len(files), "speech_minutes": sum(r["speech_s"] for r in files) / 60.0,
            "seconds": elapsed}


def write_sample(path: str | Path, seed: int = 0, max_s: float = 18.0) -> float:
    """Write the demo speech WAV (``sim/assets/sample_speech.wav``); return its duration."""
    utt = synth.sample_speech(seed, max_s)
    synth.write_wav(path, utt.audio)
    return utt.duration_s
