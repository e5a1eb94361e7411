"""``headsync predict AUDIO OUT.csv``: head motion for an audio file, as fast as possible.

AUDIO is WAV, FLAC, OGG (Vorbis, Opus) or MP3, any rate or channel count (read by
:mod:`headsync.controller.audio.ingest`, as ``headsync run`` reads a file).

It runs the same streaming pipeline as ``headsync run`` (MFCC, regressor, motion filter,
head mapper) over the file in one-second blocks and writes the filtered rotation vectors as
a motion CSV (``time,rx,ry,rz``, 100 Hz, radians), optionally the joint targets too.
"""

from __future__ import annotations

import argparse

from headsync.controller.config import FILTER_METHODS, MODES


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``predict`` to the ``headsync`` parser."""
    p = sub.add_parser(
        "predict", help="predict head motion for an audio file (batch, faster than real time)",
        description="Run the streaming pipeline over AUDIO (WAV, FLAC, OGG/Opus or MP3) as "
                    "fast as possible and write the filtered head motion as a motion CSV "
                    "(time,rx,ry,rz at 100 Hz).")
    p.add_argument("audio", metavar="AUDIO",
                   help="input audio: WAV, FLAC, OGG/Opus or MP3, any rate or channel count")
    p.add_argument("output", metavar="OUT.csv", help="motion CSV to write")
    p.add_argument("--config", metavar="FILE", help="pipeline config (merged onto the defaults)")
    p.add_argument("--filter", choices=FILTER_METHODS, default=None,
                   help="motion filter (default: filter.method of the config)")
    p.add_argument("--mode", choices=MODES, default=None,
                   help="model pair: paper or low-latency (default: mode of the config)")
    p.add_argument("--joints", metavar="OUT_JOINTS.csv",
                   help="also write the joint targets (time,pan,tilt,roll in radians)")
    p.add_argument("--raw", metavar="OUT_RAW.csv",
                   help="also write the regressor's unfiltered motion CSV")
    p.set_defaults(func=run_predict)


def write_joints_csv(path: str, joints, fs: float) -> None:
    """Joint targets (n, 3) as ``time,pan,tilt,roll`` at ``fs`` Hz."""
    import csv
    from pathlib import Path

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("time", "pan", "tilt", "roll"))
        for i, (pan, tilt, roll) in enumerate(joints):
            w.writerow([f"{i / fs:.6f}", f"{pan:.9g}", f"{tilt:.9g}", f"{roll:.9g}"])


def run_predict(args: argparse.Namespace) -> int:
    """``headsync predict``: run the pipeline over an audio file and write motion CSV."""
    import time

    from headsync.controller.config import load_config
    from headsync.controller.motion_io import write_motion_csv
    from headsync.controller.pipeline import build_pipeline, read_wav
    from headsync.core.rates import FRAME_RATE_HZ, SAMPLE_RATE_HZ

    cfg = load_config(args.config)
    audio = read_wav(args.audio)
    pipeline = build_pipeline(cfg, args.mode, filter_method=args.filter)
    t0 = time.perf_counter()
    frames = pipeline.run(audio)
    elapsed = time.perf_counter() - t0
    write_motion_csv(args.output, frames.filtered)
    if args.joints:
        write_joints_csv(args.joints, frames.targets, FRAME_RATE_HZ)
    if args.raw:
        write_motion_csv(args.raw, frames.raw)
    seconds = len(audio) / SAMPLE_RATE_HZ
    speed = seconds / elapsed if elapsed > 0 else float("inf")
    print(f"{args.output}: {len(frames)} frames ({seconds:.2f} s of audio), mode "
          f"{pipeline.mode}, filter {pipeline.filter_name}, look-ahead "
          f"{pipeline.lookahead_ms:.1f} ms, {speed:.0f}x real time")
    return 0
