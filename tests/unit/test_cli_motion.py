"""`headsync filter / noise / evaluate`: the motion tools as a user runs them."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from headsync.controller.cli import main
from headsync.controller.motion_io import read_motion_csv, write_motion_csv, write_vad_csv
from tests.helpers import head_motion


@pytest.fixture
def motion_csv(tmp_path):
    m = head_motion(6.0) + 0.01 * np.random.default_rng(0).normal(size=(600, 3))
    path = tmp_path / "ref.csv"
    write_motion_csv(path, m)
    return path


@pytest.mark.parametrize("argv", [["--help"], ["filter", "--help"], ["evaluate", "--help"],
                                  ["noise", "--help"], ["config", "check", "--help"]])
def test_help_works(argv):
    proc = subprocess.run([sys.executable, "-m", "headsync.controller.cli", *argv],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "usage: headsync" in proc.stdout


@pytest.mark.parametrize("method", ["mva", "gaussian", "savgol", "one_euro", "none"])
def test_filter_writes_smoother_motion(tmp_path, motion_csv, method):
    out = tmp_path / "out.csv"
    assert main(["filter", "--method", method, str(motion_csv), str(out)]) == 0
    raw, filtered = read_motion_csv(motion_csv), read_motion_csv(out)
    assert filtered.shape == raw.shape
    jitter = lambda m: np.abs(np.diff(m, 2, axis=0)).mean()  # noqa: E731
    if method == "none":
        assert np.allclose(filtered, raw, atol=1e-8)
    else:
        assert jitter(filtered) < 0.5 * jitter(raw)


def test_filter_parameters_from_flags(tmp_path, motion_csv):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    main(["filter", "--method", "gaussian", "--sigma", "1", str(motion_csv), str(a)])
    main(["filter", "--method", "gaussian", "--sigma", "10", str(motion_csv), str(b)])
    assert np.abs(np.diff(read_motion_csv(b), axis=0)).mean() < \
        np.abs(np.diff(read_motion_csv(a), axis=0)).mean()


def test_match_hf(tmp_path, motion_csv, capsys):
    smoothed = tmp_path / "smoothed.csv"
    main(["filter", "--method", "gaussian", "--sigma", "4", str(motion_csv), str(smoothed)])
    capsys.readouterr()
    assert main(["filter", str(motion_csv), "--match-hf-of", str(smoothed), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["gaussian_sigma"] == pytest.approx(4.0, rel=0.05)


def test_noise_and_evaluate(tmp_path, motion_csv, capsys):
    noisy = tmp_path / "noisy.csv"
    assert main(["noise", "--kind", "gaussian", "--seed", "1", str(motion_csv), str(noisy)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(motion_csv), str(motion_csv), "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["mse"] == 0 and same["local_cca"] == pytest.approx(1.0)
    assert same["symmetrised_kl"] == 0
    vad = tmp_path / "vad.csv"
    write_vad_csv(vad, np.r_[np.zeros(100), np.ones(500)])
    assert main(["evaluate", str(motion_csv), str(noisy), "--vad", str(vad)]) == 0
    table = capsys.readouterr().out
    assert "local_cca" in table and re.search(r"frames\s+500\n", table)


@pytest.mark.parametrize("argv, culprit", [
    (["filter", "--method", "mva", "MISSING.csv", "out.csv"], "MISSING.csv: file not found"),
    (["filter", "--method", "savgol", "--window", "10", "REF", "out.csv"], "savgol"),
    (["filter", "--method", "mva", "--window", "0", "REF", "out.csv"], "filter.mva.window"),
    (["noise", "--kind", "dropout", "--rate", "1.5", "REF", "out.csv"], "dropout rate"),
    (["evaluate", "REF", "SHORT"], "differ by more than 1 s"),
    (["evaluate", "REF", "REF", "--vad", "SILENT"], "no speaking region"),
    (["filter", "--method", "mva", "BAD", "out.csv"], "BAD.csv:3: column 'ry'"),
])
def test_bad_input_exits_2_naming_the_culprit(tmp_path, motion_csv, capsys, argv, culprit):
    write_motion_csv(tmp_path / "SHORT.csv", head_motion(2.0))
    write_vad_csv(tmp_path / "SILENT.csv", np.zeros(600))
    (tmp_path / "BAD.csv").write_text("time,rx,ry,rz\n0,0,0,0\n0.01,0,nan,0\n")
    subst = {"REF": str(motion_csv), "SHORT": str(tmp_path / "SHORT.csv"),
             "SILENT": str(tmp_path / "SILENT.csv"), "BAD": str(tmp_path / "BAD.csv"),
             "out.csv": str(tmp_path / "out.csv"), "MISSING.csv": str(tmp_path / "MISSING.csv")}
    assert main([subst.get(a, a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert culprit in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.csv").exists()
