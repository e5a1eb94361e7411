"""The synthesised talking-head corpus: deterministic, speaker-disjoint, realistic motion.

Corpora here are a few minutes at most (espeak-ng makes a minute of speech in about a
second on this machine, flite and festival a few). The statistics tests measure a 3-minute
corpus per file as models/reference/speech_coupling.json measures people (how the head
follows the speech: loudness/speed coupling, calmer pauses, amplitudes, no pose offset in
pauses) and compare its spectrum with models/reference/head_motion_stats.json, within the
bands stated below.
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

pytestmark = pytest.mark.system  # espeak-ng, flite, festival

REFERENCE = REPO_ROOT / "models" / "reference" / \
    "head_motion_stats.json"
PEOPLE = REPO_ROOT / "models" / "reference" / "speech_coupling.json"
AXES = ("pitch", "yaw", "roll")


@pytest.fixture(autouse=True)
def _engines():
    for program in ("espeak-ng", "flite", "festival"):
        require_executable(program)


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


def test_speakers_are_voiced_by_espeak_flite_and_festival_and_keep_their_voice():
    from headsync.models.corpus.speakers import (
        ESPEAK_NG,
        FESTIVAL,
        FLITE,
        PAIRED_VOICES,
        make_speakers,
        make_splits,
    )

    speakers = make_speakers(12, seed=0)
    assert {s.engine for s in speakers} == {ESPEAK_NG, FLITE, FESTIVAL}
    assert len({(s.engine, s.voice) for s in speakers}) == 12
    assert sum(s.engine != ESPEAK_NG for s in speakers) == 6
    assert make_speakers(12, seed=0) == speakers  # the seed decides
    # the first speaker (the demo sample's) stays an espeak-ng voice for every seed
    assert all(make_speakers(n, seed)[0].engine == ESPEAK_NG for n in (1, 3, 12)
               for seed in range(5))
    # validation and test voices are of people no training voice shares (kal and slt are
    # recorded in both engines)
    shared = {v for pair in PAIRED_VOICES for _, v in pair}
    splits = make_splits([s.name for s in speakers])
    held_out = [s for s in speakers if s.name in splits["val"] + splits["test"]]
    assert all(s.voice not in shared for s in held_out)
    assert any(s.engine != ESPEAK_NG for s in held_out)


@pytest.mark.parametrize("engine, voice", [
    ("espeak-ng", "en-gb+m3"), ("flite", "slt"), ("flite", "rms"), ("festival", "ked_diphone"),
    ("festival", "cmu_us_slt_arctic_hts")])
def test_every_engine_speaks_deterministically_at_16_khz(engine, voice):
    import dataclasses

    from headsync.models.corpus import synth
    from headsync.models.corpus.speakers import make_speakers

    style = dataclasses.replace(make_speakers(1, seed=0)[0], engine=engine, voice=voice,
                                warp=1.05 if engine != "espeak-ng" else 1.0)
    text = "Well, the old bridge near the station was quite beautiful."
    a = synth.speak(text, style, 160, 45, 120)
    b = synth.speak(text, style, 160, 45, 120)
    assert a.dtype == np.float32 and np.array_equal(a, b)
    assert 1.5 < len(a) / 16000 < 8.0 and np.abs(a).max() > 0.05
    slower = synth.speak(text, style, 120, 45, 120)
    assert len(slower) > 1.1 * len(a)  # the speaker's rate reaches every engine


def test_speaker_styles_of_older_corpora_still_load():
    from headsync.models.corpus.speakers import ESPEAK_NG, SpeakerStyle, make_speakers

    style = make_speakers(1, seed=0)[0]
    old = {k: v for k, v in style.to_dict().items() if k not in ("engine", "warp")}
    loaded = SpeakerStyle.from_dict(old)
    assert loaded.engine == ESPEAK_NG and loaded.warp == 1.0
    assert SpeakerStyle.from_dict(style.to_dict()) == style


def ratios(result: dict, metric: str) -> np.ndarray:
    return np.array([r["ratio"] for r in result["rows"] if r["metric"] == metric])


def rows(result: dict, metric: str) -> list[dict]:
    return [r for r in result["rows"] if r["metric"] == metric]


# --- against people: speech_coupling.json, measured per file ------------------------------

@pytest.fixture(scope="module")
def people() -> dict:
    return json.loads(PEOPLE.read_text())["people"]


@pytest.fixture(scope="module")
def coupling(stats_corpus) -> dict:
    """Per-file speech coupling of the statistics corpus (the reference's measures), with
    the mean pose in pauses minus that in speech (deg) beside them."""
    from headsync.controller.audio.ingest import read_conditioned
    from headsync.controller.metrics import frame_loudness, speaking_mask, speech_coupling

    per_file: dict[str, list] = {}
    for csv in sorted(stats_corpus.glob("*/*.csv")):
        if csv.name.endswith(".vad.csv"):
            continue
        audio = read_conditioned(csv.with_suffix(".wav"))
        motion = read_motion_csv(csv)
        motion = motion[:min(len(motion), 1 + len(audio) // 160)]
        for key, value in speech_coupling(audio, motion).items():
            per_file.setdefault(key, []).append(value)
        deg = np.rad2deg(motion)
        talking = speaking_mask(frame_loudness(audio, len(motion)))
        per_file.setdefault("pause_offset_deg", []).append(
            deg[~talking].mean(axis=0) - deg[talking].mean(axis=0))
    return {k: np.asarray(v, dtype=float) for k, v in per_file.items()}


# Bands (generated / people, per axis, on the per-file medians) for 3 minutes of 3
# speakers: speakers differ from the median person by more than this, so the bands are
# looser than what the 60-minute corpus achieves (REPORT.md).
PEOPLE_BANDS = {
    "angle_std_deg": (0.6, 1.6),
    "velocity_std_deg_s": (0.6, 1.6),
    "power_share_above_5hz_percent": (0.3, 3.0),
}


@pytest.mark.parametrize("key", sorted(PEOPLE_BANDS))
def test_amplitude_velocity_and_fine_motion_are_a_persons(coupling, people, key):
    generated = np.median(coupling[key], axis=0)
    real = np.asarray(people[{"velocity_std_deg_s": "velocity_std_deg_s_5hz_lowpass",
                              "angle_std_deg": "angle_std_deg_per_clip"}.get(key, key)]
                      ["median"])
    lo, hi = PEOPLE_BANDS[key]
    ratio = generated / real
    bad = {a: round(float(r), 3) for a, r in zip(AXES, ratio, strict=True) if not lo <= r <= hi}
    assert not bad, f"{key}: generated/people outside [{lo}, {hi}]: {bad}"


def test_head_moves_faster_when_the_voice_is_louder_as_people_do(coupling, people):
    corr = coupling["loudness_speed_corr"]
    real = people["loudness_speed_corr"]
    # the median file couples like the median person (within the people's middle half, a
    # little wider for five files), and nearly every file couples positively (9 of 10)
    assert real["q25"] - 0.05 <= np.median(corr) <= real["q75"] + 0.05, corr
    assert np.mean(corr > 0) >= 0.8, corr
    # not the procedural sway's lock-step (0.81): speech drives the head, loosely
    assert corr.max() < 0.6, corr


def test_pauses_are_calmer_than_speech_but_not_frozen(coupling, people):
    ratio = np.median(coupling["pause_over_speaking_velocity_std"], axis=0)
    real = np.asarray(people["pause_over_speaking_velocity_std"]["median"])
    assert np.all(np.abs(ratio - real) < 0.15), dict(zip(AXES, ratio.round(3), strict=True))
    assert np.all(ratio > 0.6) and np.all(ratio < 1.1), ratio


def test_no_pose_offset_between_pauses_and_speech(coupling):
    # the head is not held higher (or turned) while speaking than in pauses: a systematic
    # offset teaches a regressor to move the head whenever the speech stops (the first
    # corpora had +5 deg of pitch)
    offset = coupling["pause_offset_deg"].mean(axis=0)
    assert np.all(np.abs(offset) < 0.75), dict(zip(AXES, offset.round(3), strict=True))


# --- against the pooled head-motion reference: spectrum and cross-axis coupling -------------

ABOVE_1HZ_BAND = (0.4, 1.6)       # share of angle power above 1 Hz
ABOVE_2HZ_BAND = (0.2, 1.5)       # share above 2 Hz (roll is smooth: see the report)
ABOVE_5HZ_BAND = (0.02, 1.0)      # the reference's >5 Hz power is mostly tracker jitter


@pytest.mark.parametrize("metric, band", [
    ("angle power above 1 Hz (fraction)", ABOVE_1HZ_BAND),
    ("angle power above 2 Hz (fraction)", ABOVE_2HZ_BAND),
    ("angle power above 5 Hz (fraction)", ABOVE_5HZ_BAND),
])
def test_generated_motion_spectrum_is_within_band_of_real_head_motion(stats_corpus, metric,
                                                                       band):
    result = compare_to_reference(stats_corpus, REFERENCE)
    r = ratios(result, metric)
    assert len(r) == 3, metric
    lo, hi = band
    bad = {row["axis"]: round(row["ratio"], 3) for row in rows(result, metric)
           if not lo <= row["ratio"] <= hi}
    assert not bad, f"{metric}: generated/real outside [{lo}, {hi}]: {bad}"


def test_cross_axis_coupling_is_like_real(stats_corpus):
    result = compare_to_reference(stats_corpus, REFERENCE)
    for row in rows(result, "velocity corr, 5 Hz low-pass"):
        assert abs(row["generated"] - row["reference"]) < 0.3, row
    for row in rows(result, "angle corr"):  # slow drift of three speakers: looser
        assert abs(row["generated"] - row["reference"]) < 0.45, row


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


def test_a_missing_engine_is_named_with_its_debian_packages_before_any_work(tmp_path,
                                                                          monkeypatch):
    import shutil

    from headsync.core.errors import RuntimeFailure
    from headsync.models.corpus import synth

    real_which = shutil.which
    monkeypatch.setattr(synth.shutil, "which",
                        lambda name: None if name == "festival" else real_which(name))
    with pytest.raises(RuntimeFailure, match="apt-get install festival festvox-kallpc16k"):
        generate(tmp_path / "c", minutes=1.0, speakers=12, seed=0)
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
