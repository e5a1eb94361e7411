"""``headsync filter``, ``headsync noise`` and ``headsync evaluate``: motion CSV tools."""

from __future__ import annotations

import argparse
import json
import logging
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger(__name__)


# local CCA compares 500 ms windows; a shorter motion has no metric that means anything
MIN_EVALUATE_FRAMES = 50

def register(sub: argparse._SubParsersAction) -> None:
    """Add the motion CSV tools ``filter``, ``noise`` and ``evaluate`` to the parser."""
    from headsync.controller.config import FILTER_METHODS

    p = sub.add_parser("filter", help="filter a motion CSV, or match baselines' >5 Hz power",
                       description="Filter a motion CSV (time,rx,ry,rz) with one of the "
                       "motion filters, or with --match-hf-of choose the moving-average window "
                       "and Gaussian sigma whose output has the same share of power above 5 Hz "
                       "as another file (the paper's rule).")
    p.add_argument("input", help="motion CSV to filter")
    p.add_argument("output", nargs="?", help="motion CSV to write (not needed with --match-hf-of)")
    p.add_argument("--method", choices=FILTER_METHODS, default="mva")
    p.add_argument("--config", help="pipeline config whose [filter] parameters to use")
    p.add_argument("--mode", choices=("paper", "low-latency"), default=None,
                   help="which autoencoder (ae) model pair to use")
    p.add_argument("--window", type=int, help="mva/savgol window (frames)")
    p.add_argument("--sigma", type=float, help="Gaussian sigma (frames)")
    p.add_argument("--order", type=int, help="Savitzky–Golay polynomial order")
    p.add_argument("--min-cutoff", type=float, help="One Euro min cutoff (Hz)")
    p.add_argument("--beta", type=float, help="One Euro beta")
    p.add_argument("--d-cutoff", type=float, help="One Euro derivative cutoff (Hz)")
    p.add_argument("--match-hf-of", metavar="OTHER.csv",
                   help="print the MVA window and Gaussian sigma matching OTHER's >5 Hz share")
    p.add_argument("--json", action="store_true", help="with --match-hf-of: print JSON")
    p.set_defaults(func=run_filter)

    n = sub.add_parser("noise", help="add the paper's dropout or Gaussian noise to a motion CSV")
    n.add_argument("input")
    n.add_argument("output")
    n.add_argument("--kind", choices=("dropout", "gaussian"), required=True)
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--rate", type=float, default=0.5, help="dropout: share of frames dropped")
    n.add_argument("--window", type=int, default=50, help="dropout: block length (frames)")
    n.add_argument("--sigma", type=float, default=0.2,
                   help="gaussian: std in units of each axis' std (normalised data)")
    n.set_defaults(func=run_noise)

    e = sub.add_parser("evaluate", help="compare a predicted motion CSV with a reference",
                       description="Print MSE, normalised MSE, local CCA, symmetrised KL, "
                       "SPARC and >5 Hz power share of PREDICTION against REFERENCE. Local "
                       "CCA and SPARC are computed per speaking region (the whole file "
                       "without --vad) and averaged weighted by length. SPARC: a region up "
                       "to 5 s is measured whole; a longer one (and a long file without "
                       "--vad) is the mean over its 5 s windows, since SPARC only compares "
                       "on equal lengths (before, a whole file was one SPARC, whose FFT "
                       "grew with the file). Memory is bounded: the motion itself (24 bytes "
                       "a frame per file) plus a few MB (and 8 bytes a frame of loudness "
                       "with --audio). With --audio, how each motion follows that speech "
                       "(models/reference/speech_coupling.json) is added, measured over "
                       "the whole files whatever --vad says: the measures have their own "
                       "speaking mask (frames within 30 dB of the clip's 95th-percentile "
                       "level).")
    e.add_argument("reference")
    e.add_argument("prediction")
    e.add_argument("--vad", metavar="MASK.csv",
                   help="voice-activity CSV (time,speaking): evaluate speaking regions only")
    e.add_argument("--audio", metavar="AUDIO",
                   help="the speech both motions go with (WAV, FLAC, OGG/Opus or MP3, any "
                   "rate): also report how each motion follows it (loudness/speed rank "
                   "correlation, angle and 5 Hz velocity std, pause/speaking ratio, >5 Hz "
                   "share per axis; models/reference/speech_coupling.json) and the "
                   "correlation of their 250 ms speed envelopes, over the whole files")
    e.add_argument("--json", action="store_true", help="print JSON instead of a table")
    e.set_defaults(func=run_evaluate)


# The config key each filter flag overrides, so a bad value is reported as the flag.
FILTER_FLAGS = {"filter.method": "--method", "filter.mva.window": "--window",
                "filter.savgol.window": "--window", "filter.savgol.order": "--order",
                "filter.gaussian.sigma": "--sigma", "filter.one_euro.min_cutoff_hz":
                "--min-cutoff", "filter.one_euro.beta": "--beta",
                "filter.one_euro.d_cutoff_hz": "--d-cutoff"}


def _filter_overrides(args: argparse.Namespace) -> dict:
    table: dict = {}
    pairs = {"mva": {"window": args.window}, "gaussian": {"sigma": args.sigma},
             "savgol": {"window": args.window, "order": args.order},
             "one_euro": {"min_cutoff_hz": args.min_cutoff, "beta": args.beta,
                          "d_cutoff_hz": args.d_cutoff}}
    for method, params in pairs.items():
        given = {k: v for k, v in params.items() if v is not None}
        if given and method == args.method:
            table[method] = given
    return {"filter": {"method": args.method, **table}}


def run_filter(args: argparse.Namespace) -> int:
    """``headsync filter``: filter a motion CSV, or match baselines' >5 Hz power share."""
    from headsync.controller.config import load_config
    from headsync.controller.filters import make_filter
    from headsync.controller.motion_io import read_motion_csv, write_motion_csv
    from headsync.core.errors import InputError
    from headsync.core.files import check_outputs

    if not args.match_hf_of:
        if not args.output:
            raise InputError("OUTPUT is required unless --match-hf-of is given")
        check_outputs([("OUTPUT", args.output)], inputs=[args.input, args.config],
                      make_folders=True)
    motion = read_motion_csv(args.input)
    if args.match_hf_of:
        from headsync.controller.filters.matching import match_hf_share
        from headsync.controller.metrics import hf_power_share

        target = hf_power_share(read_motion_csv(args.match_hf_of))
        m = match_hf_share(motion, target)
        if args.json:
            print(json.dumps(m.__dict__, indent=2))
        else:
            print(f"target share of power above 5 Hz: {m.target_share:.5f} "
                  f"({args.match_hf_of})")
            print(f"moving average: window {m.mva_window} frames (share {m.mva_share:.5f})")
            print(f"Gaussian:       sigma {m.gaussian_sigma:g} frames "
                  f"(share {m.gaussian_share:.5f})")
        return 0
    cfg = load_config(args.config, overrides=_filter_overrides(args), flags=FILTER_FLAGS)
    stage = make_filter(cfg, args.method, args.mode)
    write_motion_csv(args.output, stage.offline(motion))
    log.info("%s: %d frames, look-ahead %d frames", args.method, len(motion),
             stage.latency_frames)
    return 0


def run_noise(args: argparse.Namespace) -> int:
    """``headsync noise``: add dropout or Gaussian noise to a motion CSV."""
    from headsync.controller.motion_io import read_motion_csv, write_motion_csv
    from headsync.controller.noise import add_noise
    from headsync.core.errors import InputError
    from headsync.core.files import check_outputs

    # the parameters checked here, as flags: the noise functions' own errors ("range() arg 3
    # must not be zero", "scale < 0") name no flag
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: must be >= 0")
    if args.kind == "dropout":
        if not 0.0 <= args.rate <= 1.0:
            raise InputError(f"--rate {args.rate:g}: the dropout rate must be in [0, 1]")
        if args.window < 1:
            raise InputError(f"--window {args.window}: the dropout block must be >= 1 frame")
    elif not 0.0 <= args.sigma < float("inf"):
        raise InputError(f"--sigma {args.sigma:g}: the noise std must be a number >= 0")
    check_outputs([("OUTPUT", args.output)], inputs=[args.input], make_folders=True)
    motion = read_motion_csv(args.input)
    params = ({"rate": args.rate, "window": args.window} if args.kind == "dropout"
              else {"sigma": args.sigma})
    try:
        noisy = add_noise(args.kind, motion, args.seed, **params)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    write_motion_csv(args.output, noisy)
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    """``headsync evaluate``: score a predicted motion CSV against a reference."""
    from headsync.controller.metrics import evaluate
    from headsync.controller.motion_io import read_motion_csv, read_vad_csv
    from headsync.core.errors import InputError
    from headsync.core.rates import FRAME_RATE_HZ

    ref = read_motion_csv(args.reference)
    pred = read_motion_csv(args.prediction)
    if abs(len(ref) - len(pred)) > FRAME_RATE_HZ:
        raise InputError(f"{args.prediction}: {len(pred)} frames, but {args.reference} has "
                         f"{len(ref)} (differ by more than 1 s)")
    n = min(len(ref), len(pred))
    if n < MIN_EVALUATE_FRAMES:
        shorter = args.reference if len(ref) == n else args.prediction
        raise InputError(f"{shorter}: {n} frames; evaluating needs at least "
                         f"{MIN_EVALUATE_FRAMES} (one 500 ms window of local CCA)")
    vad = read_vad_csv(args.vad)[:n] if args.vad else None
    # the audio is read before any metric: a bad file fails fast, naming it
    loudness = audio_frame_loudness(args.audio, n) if args.audio else None
    try:
        result: dict = evaluate(ref[:n], pred[:n], vad)
    except ValueError as exc:
        raise InputError(f"{args.vad or args.prediction}: {exc}") from None
    if loudness is not None:
        result.update(coupling_rows(loudness, ref[:n], pred[:n]))
    if args.json:
        print(json.dumps(_json_safe(result), indent=2))
    else:
        width = max(len(k) for k in result)
        for k, v in result.items():
            print(f"{k.ljust(width)}  {_cell(v)}")
    return 0


def audio_frame_loudness(path: str, n_frames: int) -> np.ndarray:
    """10 ms RMS loudness of an audio file, one value per motion frame (``n_frames``).

    The file is read and conditioned as ``headsync run`` / ``predict`` read it (the streaming
    twins of :func:`~headsync.controller.audio.ingest.read_conditioned`: decode, downmix,
    resample to 16 kHz, condition), a second at a time, so a long file needs no more memory
    than its loudness frames.

    Raises:
        InputError: the file is not readable audio, or its length is more than 1 s away from
            the motion's (the motion is not for this audio).
    """
    from headsync.controller.audio.conditioning import InputConditioner
    from headsync.controller.audio.ingest import AudioReader
    from headsync.controller.metrics import stream_frame_loudness
    from headsync.core.errors import InputError
    from headsync.core.rates import FRAME_RATE_HZ, HOP_SAMPLES

    with AudioReader(path) as reader:
        conditioner = InputConditioner(name=reader.path.name, warn_silence=False)
        loudness = stream_frame_loudness((conditioner.process(c) for c in reader.chunks()),
                                         n_frames)
    audio_frames = 1 + conditioner.samples // HOP_SAMPLES
    if abs(audio_frames - n_frames) > FRAME_RATE_HZ:
        raise InputError(f"{path}: {audio_frames / FRAME_RATE_HZ:.2f} s of audio, but the "
                         f"motion is {n_frames / FRAME_RATE_HZ:.2f} s (differ by more than 1 s)")
    return loudness


def coupling_rows(loudness: np.ndarray, reference: np.ndarray, prediction: np.ndarray
                  ) -> dict:
    """The speech-coupling measures of both motions and their speed-envelope correlation.

    Keys are the :func:`~headsync.controller.metrics.speech_coupling` names with
    ``_reference`` / ``_prediction`` appended (per-axis values as [pitch, yaw, roll]), plus
    ``speaking_share`` (of the audio) and ``speed_envelope_corr``.
    """
    from headsync.controller.metrics import speech_coupling_from_loudness, speed_envelope_corr

    rows: dict = {}
    for name, motion in (("reference", reference), ("prediction", prediction)):
        c = speech_coupling_from_loudness(loudness, motion)
        rows.setdefault("speaking_share", c["speaking_share"])
        for key in COUPLING_KEYS:
            rows[f"{key}_{name}"] = c[key]
    rows["speed_envelope_corr"] = speed_envelope_corr(reference, prediction)
    return rows


# speech_coupling's per-clip measures, in the order evaluate prints them
COUPLING_KEYS = ("loudness_speed_corr", "angle_std_deg", "velocity_std_deg_s",
                 "pause_over_speaking_velocity_std", "power_share_above_5hz_percent")


def _cell(v: object) -> str:
    """A table cell: floats to 6 significant digits, per-axis lists as p / y / r."""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return " / ".join(_cell(x) for x in v)
    return str(v)


def _json_safe(v: object) -> object:
    """NaN and infinities as null: JSON has no NaN (a clip without pauses has no ratio)."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
