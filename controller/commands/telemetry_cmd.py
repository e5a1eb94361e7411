"""``headsync telemetry plot FILE [--out PNG]``: draw a run's telemetry."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``telemetry plot`` to the ``headsync`` parser."""
    p = sub.add_parser("telemetry", help="inspect telemetry recorded by `headsync run`")
    tsub = p.add_subparsers(dest="telemetry_command", required=True, metavar="ACTION")
    plot = tsub.add_parser(
        "plot", help="plot energy, motion, joint targets vs read-back and latency",
        description="Draw a telemetry CSV written by `headsync run --telemetry FILE`: audio "
                    "energy, raw and filtered motion, joint targets against read-back "
                    "positions, and per-frame latency. Works on files cut short by a crash.")
    plot.add_argument("file", help="telemetry CSV")
    plot.add_argument("--out", default=None, help="PNG to write (default: FILE with .png; "
                      "a folder: FILE's name with .png in it)")
    plot.set_defaults(func=run_plot)


def run_plot(args: argparse.Namespace) -> int:
    """``headsync telemetry plot``: draw a telemetry CSV recorded by ``headsync run``."""
    from headsync.controller.telemetry import read_telemetry
    from headsync.core.errors import InputError
    from headsync.core.files import check_outputs

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    if args.out and out.is_dir():
        out = out / Path(args.file).with_suffix(".png").name
    # a FILE named x.png would be its own default output; checked before the plot is drawn
    check_outputs([("--out" if args.out else "the plot", out)], inputs=[args.file],
                  make_folders=True)
    tel = read_telemetry(args.file)
    if len(tel) == 0:
        raise InputError(f"{args.file}: telemetry holds no rows")
    plot_telemetry(tel, out)
    print(f"wrote {out} ({len(tel)} rows{', file was cut short' if tel.truncated else ''})")
    return 0


def _ms(value: object) -> str:
    """A metadata duration for the title: ``250 ms``, or ``?`` if it is not a number."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{value:.0f} ms"
    return "?"


def plot_telemetry(tel, out: Path) -> None:
    """Four stacked panels sharing the time axis (seconds from the first row)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from headsync.core.errors import InputError
    from headsync.core.files import atomic_output

    t = tel["t"] - tel["t"][0]
    phase = tel["phase"]
    written = phase != "dropped"
    run = phase == "run"
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    ax = axes[0]
    ax.plot(t[run], tel["energy"][run], lw=0.8, color="0.3")
    ax.set_ylabel("energy (dB)")
    title = (f"{tel.meta.get('input', '')}  mode {tel.meta.get('mode', '?')}  backend "
             f"{tel.meta.get('backend', '?')}  look-ahead {_ms(tel.meta.get('lookahead_ms'))}")
    ax.set_title(title.strip())
    ax = axes[1]
    raw, filt = tel.triple("raw"), tel.triple("filt")
    for k, (name, color) in enumerate(zip(("rx pitch", "ry yaw", "rz roll"), ["C0", "C1", "C2"],
                                          strict=True)):
        ax.plot(t[run], np.degrees(raw[run, k]), color=color, lw=0.6, alpha=0.4)
        ax.plot(t[run], np.degrees(filt[run, k]), color=color, lw=1.2, label=name)
    ax.set_ylabel("motion (deg)\nthin raw, thick filtered")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[2]
    sent, read = tel.triple("sent"), tel.triple("read")
    for k, (name, color) in enumerate(zip(("pan", "tilt", "roll"), ["C0", "C1", "C2"],
                                          strict=True)):
        ax.plot(t[written], np.degrees(sent[written, k]), color=color, lw=1.2, label=name)
        ax.plot(t[written], np.degrees(read[written, k]), color=color, lw=0.8, ls="--")
    ax.set_ylabel("joints (deg)\nsolid sent, dashed read")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[3]
    lat = tel["latency_ms"]
    ok = np.isfinite(lat)
    ax.plot(t[ok], lat[ok], ".", ms=2, color="0.2")
    late = (tel["late"] == 1) & written
    if late.any():
        ax.plot(t[late], lat[late], "x", ms=4, color="C3", label="late")
        ax.legend(loc="upper right", fontsize=8)
    if ok.any():
        p50, p99 = np.percentile(lat[ok], [50, 99])
        ax.set_title(f"latency p50 {p50:.1f} ms, p99 {p99:.1f} ms", fontsize=9)
    ax.set_ylabel("latency (ms)")
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        # format given: written as PNG whatever the name ends in (the name printed is real)
        with atomic_output(out, "wb") as fh:
            fig.savefig(fh, dpi=100, format="png")
    except OSError as exc:
        raise InputError(f"{out}: cannot write: {exc.strerror}") from None
    finally:
        plt.close(fig)
