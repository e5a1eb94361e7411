"""Peak memory of the batch commands on long inputs: bounded by design, not by input length.

Each figure is the peak resident set of one ``headsync`` command run in a child process,
as the child reports it at exit (``VmHWM``; see ``_PEAK_WRAPPER`` for why not its rusage).

- ``predict`` on 60 min of speech: the audio is read in blocks and the rows are written as
  they come, so the peak is imports + models + a few seconds of buffers.
- ``predict`` on 10 min and on 2 h, side by side: their ratio shows the peak does not grow
  with the input.
- ``evaluate`` on 2 M frames (5.6 h at 100 Hz): the motion is held as float64 arrays
  (48 MB per file) and every metric is reduced window by window.
- ``run --input`` a 60 min file with ``--duration 2`` (dry-run head, as fast as the file
  plays): the file is streamed, not loaded first.

Inputs are generated in a temporary folder: the long WAV repeats ``sim/assets/sample_speech.wav``
(written block by block with soundfile), the motion CSVs are written in chunks.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parents[2] / "sim" / "assets" / "sample_speech.wav"
PREDICT_60MIN_MB = 300.0
EVALUATE_2M_MB = 500.0
FLAT_RATIO = 1.2
EVAL_FRAMES = 2_000_000


def _long_wav(path: Path, seconds: float) -> None:
    """``seconds`` of speech: the sample repeated, written a block at a time."""
    import soundfile as sf

    clip, rate = sf.read(SAMPLE, dtype="int16")
    total = int(seconds * rate)
    with sf.SoundFile(path, "w", samplerate=rate, channels=1, subtype="PCM_16") as out:
        written = 0
        while written < total:
            block = clip[:total - written]
            out.write(block)
            written += len(block)


def _long_motion(path: Path, frames: int, seed: int, chunk: int = 200_000) -> None:
    """A motion CSV (time,rx,ry,rz at 100 Hz) of head-like sway plus noise, in chunks."""
    rng = np.random.default_rng(seed)
    with path.open("w") as fh:
        fh.write("time,rx,ry,rz\n")
        for start in range(0, frames, chunk):
            i = np.arange(start, min(start + chunk, frames))
            t = i / 100.0
            m = np.stack([0.1 * np.sin(2 * np.pi * f * t + p) for f, p in
                          ((0.31, 0.0), (0.23, 1.0), (0.17, 2.0))], axis=1)
            m += 0.01 * rng.normal(size=m.shape)
            np.savetxt(fh, np.column_stack([t, m]), fmt=("%.6f", "%.9g", "%.9g", "%.9g"),
                       delimiter=",")


# The CLI run in a child process that reports its own peak (VmHWM, per address space) at
# exit. Not the child's rusage: Linux carries the parent's resident size at fork into the
# child's ru_maxrss across exec, so a bench process that has loaded MuJoCo and torch by then
# (270 MB) would be measured instead of the command.
_PEAK_WRAPPER = (
    "import sys\n"
    "from headsync.controller.cli import main\n"
    "code = main(sys.argv[2:])\n"
    "hwm = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
    "open(sys.argv[1], 'w').write(hwm.split()[1])\n"
    "sys.exit(code)\n")


def _peak_rss_mb(args: list[str], cwd: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall time in s) of ``headsync ARGS`` in a child process; it must
    succeed."""
    report = cwd / "peak_kib.txt"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _PEAK_WRAPPER, str(report), *args], cwd=cwd,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        err = proc.stderr.decode(errors="replace")
        raise RuntimeError(f"{' '.join(args[-4:])}: exit {proc.returncode}: {err[-500:]}")
    return int(report.read_text()) / 1024.0, wall


def run() -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        predict = {}
        for label, seconds in (("10 min", 600), ("60 min", 3600), ("2 h", 7200)):
            wav = d / f"speech_{seconds}.wav"
            _long_wav(wav, seconds)
            predict[label] = _peak_rss_mb(["predict", wav.name, "out.csv"], d)
            if seconds != 3600:  # the 60 min file is kept for `run` below
                wav.unlink()
        mb, wall = predict["60 min"]
        rows.append({"name": "peak RSS: predict on 60 min of audio", "value": mb, "unit": "MB",
                     "target": f"<= {PREDICT_60MIN_MB:g}", "ok": mb <= PREDICT_60MIN_MB,
                     "detail": f"{3600 / wall:.0f}x real time"})
        ratio = predict["2 h"][0] / predict["10 min"][0]
        rows.append({"name": "peak RSS: predict 2 h / 10 min", "value": ratio, "unit": "x",
                     "target": f"<= {FLAT_RATIO:g}", "ok": ratio <= FLAT_RATIO,
                     "detail": f"{predict['10 min'][0]:.0f} MB -> {predict['2 h'][0]:.0f} MB"})

        ref, pred = d / "ref.csv", d / "pred.csv"
        _long_motion(ref, EVAL_FRAMES, seed=1)
        _long_motion(pred, EVAL_FRAMES, seed=2)
        mb, wall = _peak_rss_mb(["evaluate", ref.name, pred.name, "--json"], d)
        rows.append({"name": "peak RSS: evaluate on 2 M frames", "value": mb, "unit": "MB",
                     "target": f"<= {EVALUATE_2M_MB:g}", "ok": mb <= EVALUATE_2M_MB,
                     "detail": f"{wall:.1f} s"})

        mb, wall = _peak_rss_mb(["run", "--input", "speech_3600.wav", "--duration", "2",
                                 "--backend", "dry-run", "--telemetry", "", "--quiet"], d)
        rows.append({"name": "peak RSS: run --duration 2 on a 60 min file", "value": mb,
                     "unit": "MB", "target": f"<= {PREDICT_60MIN_MB:g}",
                     "ok": mb <= PREDICT_60MIN_MB, "detail": f"{wall:.1f} s"})
    return rows
