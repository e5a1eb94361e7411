"""Metrics: SPARC against the authors' reference values, CCA, KL, power share, regions."""

import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from headsync.controller.metrics import (
    angular_speed,
    evaluate,
    hf_power_share,
    local_cca,
    mse,
    normalised_mse,
    sparc,
    speaking_regions,
    symmetrised_kl,
)
from tests.helpers import REPO_ROOT

# A copy of shared/reference/sparc_vectors.json: inputs and the values the authors'
# reference implementation gives for them.
VECTORS = REPO_ROOT / "tests" / "data" / "sparc_vectors.json"


def reference_vectors():
    return json.loads(VECTORS.read_text())["vectors"]


@pytest.mark.parametrize("vec", reference_vectors(), ids=lambda v: v["name"])
def test_sparc_matches_reference_implementation(vec):
    got = sparc(np.array(vec["input"]), vec["fs"], vec["padlevel"], vec["fc"], vec["amp_th"])
    assert got == pytest.approx(vec["expected_sparc"], abs=1e-9)


def test_sparc_docstring_example():
    t = np.arange(-1, 1, 0.01)
    assert sparc(np.exp(-5 * t ** 2), 100.0) == pytest.approx(-1.41403, abs=1e-5)


@pytest.mark.parametrize("speed", [np.zeros(100), np.full(100, 0.7), np.array([1.0])])
def test_sparc_of_motionless_profile_is_zero_without_warnings(speed):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sparc(speed, 100.0) == 0.0


def test_jerky_motion_is_less_smooth():
    t = np.linspace(0, 1, 101)
    smooth = 30 * t ** 2 * (1 - t) ** 2
    jerky = smooth + 0.3 * np.random.default_rng(0).normal(size=t.size)
    assert sparc(jerky, 100.0) < sparc(smooth, 100.0) - 0.3


def test_angular_speed_of_constant_rotation():
    omega = np.array([0.0, 1.5, 0.0])  # 1.5 rad/s about the vertical axis
    t = np.arange(200) / 100
    rotvec = Rotation.from_rotvec(t[:, None] * omega).as_rotvec()
    assert angular_speed(rotvec, 100.0) == pytest.approx(np.full(199, 1.5), abs=1e-9)


def test_local_cca_of_itself_is_one_and_orthogonal_is_zero():
    t = np.arange(1000) / 100
    ref = np.stack([np.sin(2 * np.pi * f * t) for f in (2, 4, 6)], 1)
    unrelated = np.stack([np.cos(2 * np.pi * f * t) for f in (2, 4, 6)], 1)
    assert local_cca(ref, ref) == pytest.approx(1.0)
    assert local_cca(ref, 3 * ref + 1) == pytest.approx(1.0)
    assert local_cca(ref, unrelated) == pytest.approx(0.0, abs=1e-9)


def test_local_cca_separates_related_from_unrelated_noise():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3000, 3))
    related = a + 0.2 * rng.normal(size=a.shape)
    assert local_cca(a, related) > 0.95
    # Small-sample bias: 50 frames x 3 dims give about 0.35 for independent noise.
    assert local_cca(a, rng.normal(size=a.shape)) < 0.5


def test_local_cca_skips_constant_windows():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(200, 3))
    a[:100] = 0.0  # frozen head for the first second: those windows have no correlation
    assert local_cca(a, a.copy()) == pytest.approx(1.0)
    assert local_cca(np.zeros((200, 3)), np.zeros((200, 3))) == 0.0


def test_kl_identical_is_zero_and_grows_with_shift():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5000, 3))
    assert symmetrised_kl(a, a) == 0.0
    small = symmetrised_kl(a, a + 0.2)
    assert 0 < small < symmetrised_kl(a, a + 1.0)


def test_mse_and_normalised_mse():
    ref = np.stack([np.arange(10.0), 10 * np.arange(10.0), np.ones(10)], 1)
    pred = ref + np.array([1.0, 1.0, 1.0])
    assert mse(ref, pred) == 1.0
    expected = np.mean([1 / ref[:, 0].var(), 1 / ref[:, 1].var()])  # constant axis left out
    assert normalised_mse(ref, pred) == pytest.approx(expected)


def test_hf_power_share():
    t = np.arange(2000) / 100
    low = np.sin(2 * np.pi * 1 * t)
    high = np.sin(2 * np.pi * 8 * t)
    assert hf_power_share(low) < 0.01
    assert hf_power_share(high) > 0.99
    assert hf_power_share(low + high) == pytest.approx(0.5, abs=0.02)


def test_speaking_regions_and_evaluate_on_them():
    vad = np.r_[np.zeros(50), np.ones(120), np.zeros(30), np.ones(100)]
    assert speaking_regions(vad) == [slice(50, 170), slice(200, 300)]
    rng = np.random.default_rng(4)
    ref = np.cumsum(rng.normal(size=(300, 3)), 0) * 0.01
    pred = ref.copy()
    pred[vad == 0] += 1.0  # errors only in pauses: invisible in speaking regions
    result = evaluate(ref, pred, vad)
    assert result["frames"] == 220 and result["mse"] == 0.0
    assert result["local_cca"] == pytest.approx(1.0)
    assert evaluate(ref, pred)["mse"] > 0.1
