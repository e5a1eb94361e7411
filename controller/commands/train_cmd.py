"""``headsync train`` (corpus -> shipped models + report) and ``headsync report``.

torch, tqdm and matplotlib are imported inside the handlers (extra ``train``), so the rest of
the CLI works without them.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from headsync.controller.commands.flags import number_in

log = logging.getLogger(__name__)

QUICK_MINUTES = 1.0
QUICK_SPEAKERS = 4


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train`` and ``report`` to the ``headsync`` parser."""
    p = sub.add_parser(
        "train", help="train the regressor and post-filter models from a corpus",
        description="Train, select and export the four shipped models (paper and low-latency "
                    "regressor and post-filter) from a corpus folder (layout in "
                    "models/README.md), then run the architecture study, evaluate on the "
                    "test speakers and write REPORT.md.")
    p.add_argument("--corpus", help="corpus folder; with --synth, where to generate it "
                   "(default OUT/../out/corpus, or a quick corpus beside it)")
    p.add_argument("--synth", action="store_true",
                   help="generate the synthesised corpus first (models.corpus)")
    p.add_argument("--out", default="models", help="where models, cards and report go")
    p.add_argument("--quick", action="store_true",
                   help="tiny corpus (~1 min with --synth) and 1-2 epochs: a smoke test")
    p.add_argument("--epochs", type=number_in(1, 100000, kind=int),
                   help="cap the epochs of every model")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=number_in(1, 256, kind=int), default=2,
                   help="torch threads (default 2)")
    p.add_argument("--minutes", type=number_in(0, 6000, low_open=True), default=60.0,
                   help="--synth corpus length")
    p.add_argument("--speakers", type=number_in(1, 500, kind=int), default=12,
                   help="--synth speakers")
    p.add_argument("--no-study", action="store_true", help="skip Tables 1-2")
    p.add_argument("--no-report", action="store_true", help="skip evaluation and report")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run_train)

    r = sub.add_parser("report", help="evaluate the shipped models and write REPORT.md",
                       description="Evaluate the models in OUT on the corpus' test speakers "
                                   "through the runtime stages and render OUT/REPORT.md.")
    r.add_argument("--out", default="models", help="folder with the models and report_data/")
    r.add_argument("--corpus", help="corpus folder for the evaluation (default: the one "
                   "recorded in OUT/report_data/training.json)")
    r.add_argument("--no-eval", action="store_true",
                   help="only re-render from OUT/report_data/results.json")
    r.set_defaults(func=run_report)


def _default_corpus(out: Path, quick: bool) -> Path:
    # relative when OUT is: the cards and the report then name the corpus the way a reader
    # of a clone finds it, not by the training machine's absolute path
    root = out.parent / "out"
    return root / ("corpus_quick" if quick else "corpus")


def _synth(corpus: Path, minutes: float, speakers: int, seed: int, progress: bool) -> dict:
    from headsync.models.corpus.generate import generate_corpus

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="corpus synth", unit="file")

    def tick(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        return generate_corpus(corpus, minutes=minutes, n_speakers=speakers, seed=seed,
                               jobs=2, progress=tick)
    finally:
        if bar is not None:
            bar.close()


def run_train(args: argparse.Namespace) -> int:
    """``headsync train``: train, select and export the shipped models from a corpus."""
    from headsync.core.errors import InputError
    from headsync.core.files import check_output_folder
    from headsync.models.training.train import Plan, load_dataset, run_training

    t0 = time.perf_counter()
    out = Path(args.out)
    progress = not args.no_progress and sys.stderr.isatty()
    if not args.synth and not args.corpus:
        raise InputError("give --corpus DIR, or --synth to generate the synthesised corpus")
    corpus = Path(args.corpus) if args.corpus else _default_corpus(out, args.quick)
    # the outputs checked before an hour of training, not when the first model is saved
    check_output_folder("--out", out, inputs=[corpus])
    if args.synth:
        check_output_folder("--corpus", corpus)
    synth_info = None
    if args.synth:
        minutes = QUICK_MINUTES if args.quick else args.minutes
        speakers = QUICK_SPEAKERS if args.quick else args.speakers
        print(f"generating corpus: {minutes:g} min, {speakers} speakers -> {corpus}")
        synth_info = _synth(corpus, minutes, speakers, args.seed, progress)
    ds = load_dataset(corpus, progress=progress)
    for p in ds.problems:
        print(f"skipped {p}")
    print(f"corpus {corpus}: {len(ds.utterances)} utterances, {ds.minutes():.1f} min "
          f"(train {ds.minutes('train'):.1f}, val {ds.minutes('val'):.1f}, "
          f"test {ds.minutes('test'):.1f}); {len(ds.problems)} file(s) skipped")
    plan = (Plan.quick_plan(args.seed, args.threads) if args.quick
            else Plan(seed=args.seed, threads=args.threads)).with_epochs(args.epochs)
    summary = run_training(ds, out, plan, progress=progress)
    study_s = eval_s = 0.0
    if not args.quick and not args.no_study:
        from headsync.models.training.study import run_study

        ts = time.perf_counter()
        study = run_study(ds, seed=args.seed, threads=args.threads, progress=progress)
        (out / "report_data" / "study.json").write_text(json.dumps(study, indent=1) + "\n")
        study_s = time.perf_counter() - ts
    if not args.no_report:
        te = time.perf_counter()
        command = "headsync " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("headsync") \
            else f"headsync train --corpus {corpus} --out {out}"
        _evaluate_and_report(out, ds, str(corpus), command)
        eval_s = time.perf_counter() - te
    total = time.perf_counter() - t0
    _print_summary(summary, synth_info, study_s, eval_s, total, out)
    return 0


def _evaluate_and_report(out: Path, ds, corpus: str, command: str) -> Path:
    from headsync.models.training.evaluate import evaluate_models
    from headsync.models.training.report import write_report

    results = evaluate_models(ds, out)
    (out / "report_data" / "results.json").write_text(json.dumps(results) + "\n")
    bench = _postfilter_timing(out / "postfilter.onnx")
    return write_report(out, command, corpus_dir=corpus, bench=bench)


def _postfilter_timing(path: Path, repeats: int = 300) -> dict:
    """Median time of one post-filter window through onnxruntime on one thread."""
    import numpy as np

    from headsync.controller.inference import OnnxModel

    model = OnnxModel(path, "postfilter")
    x = np.random.default_rng(0).normal(size=(1, model.card.input_size)).astype(np.float32)
    for _ in range(20):
        model.run(x)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.run(x)
        times.append(time.perf_counter() - t)
    return {"ms": 1000.0 * float(np.median(times)), "repeats": repeats}


def _print_summary(summary, synth_info, study_s: float, eval_s: float, total: float,
                   out: Path) -> None:
    print("\nheadsync train: summary")
    if synth_info:
        print(f"  corpus synth        {synth_info['seconds']:7.1f} s  "
              f"{synth_info['minutes']:.1f} min, {synth_info['files']} files")
    for st in summary.stages:
        print(f"  {st.name:<28} {st.seconds:7.1f} s  {st.detail}")
    if study_s:
        print(f"  {'architecture study':<28} {study_s:7.1f} s")
    if eval_s:
        print(f"  {'evaluation + report':<28} {eval_s:7.1f} s  {out / 'REPORT.md'}")
    for name, m in summary.models.items():
        print(f"  model {name:<22} {m['bytes'] / 1e6:6.2f} MB  val nMSE {m['val_nmse']:.4f}  "
              f"onnx-vs-torch {max(m['onnx_vs_torch'].values()):.1e}")
    print(f"  total {total / 60:.1f} min")


def run_report(args: argparse.Namespace) -> int:
    """``headsync report``: evaluate the shipped models and write REPORT.md."""
    from headsync.core.errors import InputError
    from headsync.core.files import check_output_folder, check_outputs
    from headsync.models.training.report import write_report

    out = Path(args.out)
    data = out / "report_data"
    # REPORT.md and the results are written after the evaluation: refuse a bad --out first
    check_output_folder("--out", out, inputs=[args.corpus])
    if out.is_dir():
        check_outputs([("--out", out / "REPORT.md")]
                      + ([("--out", data / "results.json")] if data.is_dir() and
                         not args.no_eval else []))
    command = "headsync " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("headsync") \
        else f"headsync report --out {out}"
    corpus = args.corpus
    if corpus is None:
        try:
            corpus = json.loads((data / "training.json").read_text(encoding="utf-8"))["corpus"]
        except (OSError, KeyError, TypeError, ValueError):  # missing, not JSON, not UTF-8
            corpus = None
        if not isinstance(corpus, str):  # a training record from elsewhere: ask for --corpus
            corpus = None
    if not args.no_eval:
        if corpus is None or not Path(corpus).is_dir():
            raise InputError(f"corpus folder {corpus!r} not found: give --corpus DIR (the "
                             "corpus the models were trained on) or --no-eval")
        from headsync.models.training.train import load_dataset

        ds = load_dataset(corpus, progress=sys.stderr.isatty())
        path = _evaluate_and_report(out, ds, corpus, command)
    else:
        if not (data / "results.json").exists():
            raise InputError(f"{data / 'results.json'}: no saved results; run without "
                             "--no-eval")
        bench = _postfilter_timing(out / "postfilter.onnx")
        path = write_report(out, command, corpus_dir=corpus, bench=bench)
    print(f"wrote {path}")
    return 0
