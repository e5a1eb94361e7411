"""The synthesised talking-head corpus: deterministic, speaker-disjoint, realistic motion.

Corpora here are a few minutes at most (espeak-ng makes a minute of speech in about a second
on this machine). The statistics test compares a 3-minute corpus with the real head-motion
reference in models/reference/head_motion_stats.json within bands stated below.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from headsync.controller.cli import main as cli_main
from headsync.controller.motion_io import read_motion_csv
from headsync.core.errors import InputError
from headsync.models.corpus.calibrate import compare_to_reference
from tests.conftest import require_executable
from tests.helpers import REPO_ROOT

pytestmark = pytest.mark.system  # espeak-ng

REFERENCE = REPO_ROOT / "models" / "reference" / \
    "head_motion_stats.json"


@pytest.fixture(autouse=True)
def _espeak():
    require_executable("espeak-ng")


def digest(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` except corpus.json (which records timings)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "corpus.json"}


def generate(out: Path, minutes: float, speakers: int, seed: int, jobs: int = 1) -> dict:
    from headsync.models.corpus.generate import generate_corpus

    return generate_corpus(out, minutes=minutes, n_speakers=speakers, seed=seed, jobs=jobs)


@pytest.fixture(scope="module")
def stats_corpus(tmp_path_factory) -> Path:
    """3 minutes, 3 speakers, seed 0: the corpus the statistics test measures."""
    out = tmp_path_factory.mktemp("stats") / "corpus"
    generate(out, minutes=3.0, speakers=3, seed=0, jobs=2)
    return out


def test_same_seed_gives_identical_files_whatever_the_number_of_workers(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate(a, minutes=0.4, speakers=3, seed=5, jobs=1)
    generate(b, minutes=0.4, speakers=3, seed=5, jobs=2)
    generate(c, minutes=0.4, speakers=3, seed=6, jobs=1)
    da, db, dc = digest(a), digest(b), digest(c)
    assert len(da) == 9  # 3 speakers x (wav, csv, vad.csv)
    assert da == db
    # another seed: other sentences and other motion in every file
    assert set(dc) == set(da)
    assert all(da[k] != dc[k] for k in da)
    meta_a, meta_b = (json.loads((p / "corpus.json").read_text()) for p in (a, b))
    assert meta_a["files"] == meta_b["files"] and meta_a["speakers"] == meta_b["speakers"]


def test_corpus_has_the_planned_length_speakers_and_disjoint_splits(stats_corpus):
    meta = json.loads((stats_corpus / "corpus.json").read_text())
    speakers = sorted(meta["speakers"])
    assert len(speakers) == 3
    assert sorted(p.name for p in stats_corpus.iterdir() if p.is_dir()) == speakers
    assert meta["minutes"] >= 3.0
    s = meta["splits"]
    parts = [set(s[k]) for k in ("train", "val", "test")]
    assert all(parts) and sum(len(p) for p in parts) == 3 == len(set().union(*parts))
    # speakers differ in voice and in motion style, and keep them across their files
    voices = {meta["speakers"][k]["voice"] for k in speakers}
    assert len(voices) == 3
    for f in meta["files"]:
        assert f["utt"].startswith(f["speaker"] + "_")
        wav = stats_corpus / f["speaker"] / f"{f['utt']}.wav"
        motion = read_motion_csv(wav.with_suffix(".csv"))
        # audio and motion of a file describe the same seconds
        assert abs(len(motion) / 100.0 - f["duration_s"]) < 0.05


def test_twelve_speaker_corpus_splits_like_the_paper(tmp_path):
    from headsync.models.corpus.speakers import make_speakers, make_splits

    names = [s.name for s in make_speakers(12, seed=0)]
    s = make_splits(names)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (8, 2, 2)
    assert len(set(s["train"]) | set(s["val"]) | set(s["test"])) == 12


def ratios(result: dict, metric: str) -> np.ndarray:
    return np.array([r["ratio"] for r in result["rows"] if r["metric"] == metric])


def rows(result: dict, metric: str) -> list[dict]:
    return [r for r in result["rows"] if r["metric"] == metric]


# The bands (generated / real, per axis) a viewer-plausible corpus stays within on 3 minutes
# of 3 speakers. Individual speakers differ from the pooled real data by more than this, so
# the bands are looser than what the full 60-minute corpus achieves (see REPORT.md).
AMPLITUDE_BAND = (0.6, 1.6)       # angle std, mean removed per reference-length segment
VELOCITY_BAND = (0.6, 1.6)        # velocity std and p95 |velocity| after a 5 Hz low-pass
ABOVE_1HZ_BAND = (0.7, 1.4)       # share of angle power above 1 Hz
ABOVE_2HZ_BAND = (0.33, 1.5)      # share above 2 Hz (roll is low: see the report)
ABOVE_5HZ_BAND = (0.02, 1.0)      # the reference's >5 Hz power is mostly tracker jitter


@pytest.mark.parametrize("metric, band", [
    ("angle std (deg)", AMPLITUDE_BAND),
    ("velocity std, 5 Hz low-pass (deg/s)", VELOCITY_BAND),
    ("|velocity| p95, 5 Hz low-pass (deg/s)", VELOCITY_BAND),
    ("angle power above 1 Hz (fraction)", ABOVE_1HZ_BAND),
    ("angle power above 2 Hz (fraction)", ABOVE_2HZ_BAND),
    ("angle power above 5 Hz (fraction)", ABOVE_5HZ_BAND),
])
def test_generated_motion_statistics_are_within_band_of_real_head_motion(stats_corpus, metric,
                                                                          band):
    result = compare_to_reference(stats_corpus, REFERENCE)
    r = ratios(result, metric)
    assert len(r) == 3, metric
    lo, hi = band
    bad = {row["axis"]: round(row["ratio"], 3) for row in rows(result, metric)
           if not lo <= row["ratio"] <= hi}
    assert not bad, f"{metric}: generated/real outside [{lo}, {hi}]: {bad}"


def test_motion_is_calmer_in_pauses_and_cross_axis_coupling_is_like_real(stats_corpus):
    result = compare_to_reference(stats_corpus, REFERENCE)
    calm = rows(result, "not speaking / speaking velocity std")
    assert len(calm) == 3
    for row in calm:
        assert row["generated"] < 0.95, row  # less motion while not speaking, as in real
    for row in rows(result, "velocity corr, 5 Hz low-pass") + rows(result, "angle corr"):
        assert abs(row["generated"] - row["reference"]) < 0.3, row


def test_motion_is_smooth_and_in_a_human_range(stats_corpus):
    for csv in sorted(stats_corpus.glob("*/*.csv")):
        if csv.name.endswith(".vad.csv"):
            continue
        m = np.rad2deg(read_motion_csv(csv))
        assert np.abs(m - m.mean(axis=0)).max() < 30.0, csv  # no 30+ degree excursions
        speed = np.linalg.norm(np.gradient(m, axis=0) * 100.0, axis=1)
        assert speed.max() < 250.0, csv  # deg/s: faster than any conversational nod
        assert np.std(m, axis=0).min() > 0.3, csv  # and not a frozen head


def test_corpus_synth_cli_refuses_a_folder_that_is_not_a_corpus(tmp_path, capsys):
    (tmp_path / "thesis.txt").write_text("my data")
    code = cli_main(["corpus", "synth", "--out", str(tmp_path), "--minutes", "0.1",
                     "--speakers", "1", "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and "corpus.json" in err
    assert (tmp_path / "thesis.txt").read_text() == "my data"


@pytest.mark.parametrize("args, culprit", [
    (["--minutes", "0"], "--minutes"), (["--speakers", "0"], "--speakers"),
    (["--jobs", "0"], "--jobs")])
def test_corpus_synth_bad_arguments_exit_2_naming_the_option(tmp_path, capsys, args, culprit):
    code = cli_main(["corpus", "synth", "--out", str(tmp_path / "c"), "--quiet", *args])
    assert code == 2
    assert culprit in capsys.readouterr().err


def test_generate_refuses_bad_arguments_before_writing_anything(tmp_path):
    with pytest.raises(InputError, match="--speakers"):
        generate(tmp_path / "c", minutes=1.0, speakers=78, seed=0)
    assert not (tmp_path / "c").exists()


def test_corpus_stats_cli_prints_the_comparison_table(stats_corpus, capsys):
    code = cli_main(["corpus", "stats", str(stats_corpus), "--reference", str(REFERENCE)])
    assert code == 0
    out = capsys.readouterr().out
    assert "| angle std (deg) | pitch |" in out
    assert "angle power above 5 Hz" in out


def test_stats_default_to_the_reference_shipped_in_the_repository(stats_corpus, capsys):
    from headsync.models.corpus.calibrate import REFERENCE_PATH

    assert REFERENCE_PATH.resolve() == REFERENCE.resolve()  # works on a fresh clone
    code = cli_main(["corpus", "stats", str(stats_corpus), "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert Path(result["reference"]).resolve() == REFERENCE.resolve()
    assert result["files"] >= 3 and result["minutes"] >= 3.0
