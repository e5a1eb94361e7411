"""``headsync corpus synth|stats|sample``: the synthesised talking-head corpus."""

from __future__ import annotations

import argparse
import json
import sys

from headsync.controller.commands.flags import number_in


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``corpus synth``, ``corpus stats`` and ``corpus sample`` to the parser."""
    p = sub.add_parser("corpus", help="synthesise a talking-head corpus and check its statistics")
    csub = p.add_subparsers(dest="corpus_command", required=True, metavar="ACTION")

    s = csub.add_parser("synth", help="generate speech (espeak-ng, flite, festival) with "
                        "speech-coupled head motion, deterministic from a seed")
    s.add_argument("--out", required=True, help="output folder (a previous corpus there is "
                   "replaced; any other non-empty folder is refused)")
    s.add_argument("--minutes", type=number_in(0, 6000, low_open=True), default=60.0,
                   help="total audio, at least (60)")
    s.add_argument("--speakers", type=number_in(1, 500, kind=int), default=12,
                   help="number of speakers (12)")
    s.add_argument("--seed", type=int, default=0, help="corpus seed (0)")
    s.add_argument("--jobs", type=number_in(1, 64, kind=int), default=2,
                   help="worker processes (2)")
    s.add_argument("--name", default=None, help="corpus name in corpus.json (folder name)")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    s.set_defaults(func=run_synth)

    st = csub.add_parser("stats", help="compare a corpus's motion with real head-motion "
                         "statistics")
    st.add_argument("corpus", help="corpus folder")
    st.add_argument("--json", action="store_true", help="print the full comparison as JSON")
    st.add_argument("--speakers", default=None,
                    help="comma-separated speakers to include (default all)")
    st.add_argument("--reference", default=None, help="reference statistics JSON "
                    "(default models/reference/head_motion_stats.json, shipped)")
    st.set_defaults(func=run_stats)

    sa = csub.add_parser("sample", help="write a short demo speech WAV (<= 18 s)")
    sa.add_argument("out", help="WAV file to write, e.g. sim/assets/sample_speech.wav")
    sa.add_argument("--seed", type=int, default=0, help="seed (0)")
    sa.set_defaults(func=run_sample)


def run_synth(args: argparse.Namespace) -> int:
    """``headsync corpus synth``: generate a synthetic speech and head-motion corpus."""
    from headsync.core.files import check_output_folder
    from headsync.models.corpus.generate import generate_corpus

    check_output_folder("--out", args.out)
    tty = sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        if args.quiet:
            return
        if tty:
            print(f"\rcorpus: {done}/{total} files", end="" if done < total else "\n",
                  file=sys.stderr, flush=True)
        elif done == total or done % max(1, total // 10) == 0:
            print(f"corpus: {done}/{total} files", file=sys.stderr, flush=True)

    summary = generate_corpus(args.out, minutes=args.minutes, n_speakers=args.speakers,
                              seed=args.seed, jobs=args.jobs, name=args.name, progress=progress)
    print(f"{summary['out']}: {summary['minutes']:.1f} min ({summary['speech_minutes']:.1f} min "
          f"speaking) in {summary['files']} files, {summary['speakers']} speakers, generated in "
          f"{summary['seconds']:.1f} s")
    return 0


def run_stats(args: argparse.Namespace) -> int:
    """``headsync corpus stats``: compare a corpus's motion statistics with the reference."""
    from headsync.models.corpus.calibrate import (
        REFERENCE_PATH,
        compare_to_reference,
        format_comparison_markdown,
    )

    speakers = [s.strip() for s in args.speakers.split(",")] if args.speakers else None
    result = compare_to_reference(args.corpus, args.reference or REFERENCE_PATH, speakers)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(format_comparison_markdown(result), end="")
    return 0


def run_sample(args: argparse.Namespace) -> int:
    """``headsync corpus sample``: write a short demo speech WAV."""
    from headsync.core.files import check_outputs
    from headsync.models.corpus.generate import write_sample

    check_outputs([("OUT", args.out)], make_folders=True)
    duration = write_sample(args.out, seed=args.seed)
    print(f"{args.out}: {duration:.1f} s of speech")
    return 0
