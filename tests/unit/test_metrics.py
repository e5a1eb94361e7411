"""Metrics: SPARC against the authors' reference values, CCA, KL, power share, regions, and
how a motion follows speech (models/reference/speech_coupling.json)."""

import itertools
import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from headsync.controller.metrics import (
    angular_speed,
    angular_velocity_deg_s,
    block_means,
    evaluate,
    frame_loudness,
    hf_power_share,
    local_cca,
    local_pearson,
    loudness_speed_corr,
    motion_speed_deg_s,
    mse,
    normalised_mse,
    sparc,
    speaking_mask,
    speaking_regions,
    speech_coupling,
    speed_envelope_corr,
    stream_frame_loudness,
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


# --- local Pearson ----------------------------------------------------------------------------


def test_local_pearson_keeps_the_sign_and_the_axes_that_cca_mixes():
    t = np.arange(1000) / 100
    ref = np.stack([np.sin(2 * np.pi * f * t) for f in (0.7, 1.1, 1.7)], 1)
    assert local_pearson(ref, ref) == pytest.approx(1.0)
    assert local_pearson(ref, 3 * ref + 1) == pytest.approx(1.0)
    assert local_pearson(ref, -ref) == pytest.approx(-1.0)
    # nodding when the reference shakes: the canonical correlation still finds it
    swapped = ref[:, [1, 0, 2]]
    assert local_cca(ref, swapped) > 0.99
    assert local_pearson(ref, swapped) < local_cca(ref, swapped) - 0.3


def test_local_pearson_leaves_out_constant_axes_and_windows():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 3))
    b = a.copy()
    b[:, 2] = 0.0  # a frozen roll has no correlation: the other two axes count
    assert local_pearson(a, b) == pytest.approx(1.0)
    assert local_pearson(np.zeros((200, 3)), np.zeros((200, 3))) == 0.0
    assert local_pearson(a[:30], a[:30]) == pytest.approx(1.0)  # one window, the whole input


def test_evaluate_reports_local_cca_and_local_pearson_side_by_side():
    rng = np.random.default_rng(6)
    ref = np.cumsum(rng.normal(size=(600, 3)), 0) * 0.01
    result = evaluate(ref, -ref)
    keys = list(result)
    assert keys.index("local_pearson") == keys.index("local_cca") + 1
    assert result["local_cca"] == pytest.approx(1.0)
    assert result["local_pearson"] == pytest.approx(-1.0)


# --- speech coupling --------------------------------------------------------------------------

SR = 16000
FS = 100


def _tone(envelope: np.ndarray, hz: float = 220.0) -> np.ndarray:
    """A tone whose amplitude follows ``envelope`` (one value per 10 ms frame)."""
    amp = np.repeat(envelope, SR // FS)
    return amp * np.sin(2 * np.pi * hz * np.arange(len(amp)) / SR)


def _nodding(speed_deg_s: np.ndarray, hz: float = 1.5) -> np.ndarray:
    """Rotation vectors (rad): a yaw shake (back and forth at ``hz``) whose speed follows
    ``speed_deg_s``, one value per frame."""
    direction = np.sign(np.sin(2 * np.pi * hz * (np.arange(len(speed_deg_s)) + 0.5) / FS))
    motion = np.zeros((len(speed_deg_s), 3))
    motion[:, 1] = np.radians(np.cumsum(speed_deg_s * direction) / FS)
    return motion


def _syllables(seconds: float = 12.0, seed: int = 0) -> np.ndarray:
    """A loudness envelope per frame: 250-750 ms bursts of random level, with pauses."""
    rng = np.random.default_rng(seed)
    env = []
    while len(env) < seconds * FS:
        env += [rng.uniform(0.05, 0.5)] * int(rng.integers(25, 75))
        env += [0.0] * int(rng.integers(10, 40))
    return np.array(env[:int(seconds * FS)])


def test_frame_t_is_the_10_ms_centred_on_sample_t_times_160():
    audio = np.zeros(1600)
    audio[160 * 3 - 80] = 1.0  # first sample of frame 3
    audio[160 * 5 + 79] = 1.0  # last sample of frame 5
    loud = frame_loudness(audio)
    assert len(loud) == 1 + 1600 // 160
    assert np.flatnonzero(loud).tolist() == [3, 5]
    assert loud[3] == pytest.approx(np.sqrt(1 / 160))
    assert frame_loudness(np.full(16000, 0.5))[1:-1] == pytest.approx(np.full(99, 0.5))
    assert len(frame_loudness(audio, 20)) == 20 and frame_loudness(audio, 20)[11:].max() == 0


def test_frame_loudness_of_chunks_is_that_of_the_whole():
    audio = np.random.default_rng(7).normal(size=12345)
    whole = frame_loudness(audio)
    cuts = [0, 1, 77, 160, 4000, 4001, 12345]
    chunks = [audio[a:b] for a, b in itertools.pairwise(cuts)]
    assert stream_frame_loudness(chunks) == pytest.approx(whole, rel=1e-12)


@pytest.mark.parametrize("frames, blocks", [(0, 0), (24, 0), (25, 1), (49, 1), (50, 2)])
def test_blocks_are_consecutive_25_frames_and_a_partial_block_is_dropped(frames, blocks):
    x = np.arange(frames, dtype=float)
    means = block_means(x)
    assert len(means) == blocks
    assert means.tolist() == [12.0 + 25 * k for k in range(blocks)]
    assert block_means(np.ones((frames, 3))).shape == (blocks, 3)


def test_speed_is_the_norm_of_the_5_hz_lowpassed_velocity_in_degrees():
    t = np.arange(400) / FS
    motion = np.zeros((400, 3))
    motion[:, 1] = np.radians(10.0 * t)  # yaw at 10 deg/s
    motion[:, 0] = np.radians(-5.0 * t)  # pitch at -5 deg/s
    speed = motion_speed_deg_s(motion)
    assert len(speed) == 400  # one per frame
    # away from the ends (the zero-phase filter's start-up over its 15-frame padding)
    assert speed[50:-50] == pytest.approx(np.full(300, np.hypot(10, 5)), rel=1e-3)
    jitter = motion.copy()
    jitter[:, 2] = np.radians(0.5 * np.sin(2 * np.pi * 20 * t))  # 20 Hz: filtered out
    assert np.abs(angular_velocity_deg_s(jitter)[50:-50, 2]).max() < 0.05  # of 63 deg/s


def test_motion_whose_speed_follows_loudness_correlates_strongly_positively():
    env = _syllables()
    audio = _tone(env)
    smooth = np.convolve(env, np.ones(15) / 15, mode="same")  # a head lags the voice a bit
    follows = _nodding(40.0 * smooth)
    opposite = _nodding(40.0 * (smooth.max() - smooth))
    assert speech_coupling(audio, follows)["loudness_speed_corr"] > 0.8
    assert speech_coupling(audio, opposite)["loudness_speed_corr"] < -0.8


def test_a_motion_compared_with_itself_has_speed_envelope_corr_one():
    motion = _nodding(40.0 * _syllables(seed=1))
    assert speed_envelope_corr(motion, motion) == pytest.approx(1.0)
    assert speed_envelope_corr(motion, 2 * motion) == pytest.approx(1.0)
    other = _nodding(40.0 * _syllables(seed=2))
    assert abs(speed_envelope_corr(motion, other)) < 0.5


def test_constant_motion_or_loudness_correlates_with_nothing():
    audio = _tone(_syllables())
    still = np.tile([0.1, -0.2, 0.05], (len(audio) // 160 + 1, 1))
    c = speech_coupling(audio, still)
    assert c["loudness_speed_corr"] == 0.0
    assert c["angle_std_deg"] == pytest.approx([0.0] * 3, abs=1e-9)
    assert c["velocity_std_deg_s"] == pytest.approx([0.0] * 3, abs=1e-9)
    moving = _nodding(40.0 * _syllables(seed=3))
    assert speed_envelope_corr(still[:len(moving)], moving) == 0.0
    assert loudness_speed_corr(np.full(len(moving), 0.3), moving) == 0.0
    # fewer than three blocks: too short to measure
    assert np.isnan(loudness_speed_corr(np.ones(60), moving[:60]))


def test_speaking_mask_on_a_tone_with_silences():
    level = np.r_[np.full(100, 0.5), np.zeros(50), np.full(100, 0.5 * 10 ** (-20 / 20)),
                  np.zeros(50), np.full(100, 0.5 * 10 ** (-40 / 20)), np.zeros(20)]
    mask = speaking_mask(frame_loudness(_tone(level), len(level)))
    assert mask[1:99].all()  # the tone
    assert not mask[101:149].any()  # digital silence
    assert mask[151:249].all()  # 20 dB down: within 30 dB of the loud part
    assert not mask[301:399].any()  # 40 dB down: a pause
    assert speaking_mask(np.zeros(0)).shape == (0,)


def test_pause_speaking_ratio_and_a_clip_without_pauses():
    env = np.r_[np.full(300, 0.5), np.zeros(300), np.full(300, 0.5), np.zeros(300)]
    audio = _tone(env)
    talking_head = _nodding(30.0 * (env > 0))
    c = speech_coupling(audio, talking_head)
    assert c["speaking_share"] == pytest.approx(0.5, abs=0.02)
    assert c["pause_over_speaking_velocity_std"][1] < 0.3  # moves while speaking
    restless = _nodding(30.0 * (env == 0))
    assert speech_coupling(audio, restless)["pause_over_speaking_velocity_std"][1] > 3.0
    no_pause = speech_coupling(_tone(np.full(600, 0.5)), _nodding(np.full(600, 20.0)))
    assert all(np.isnan(r) for r in no_pause["pause_over_speaking_velocity_std"])
    assert np.isnan(c["pause_over_speaking_velocity_std"][0])  # pitch still throughout


def test_per_axis_statistics_in_degrees_and_percent():
    t = np.arange(2000) / FS
    motion = np.stack([np.radians(2.0 * np.sin(2 * np.pi * 0.5 * t)),
                       np.radians(3.0 + np.sin(2 * np.pi * 8 * t)),  # offset: mean removed
                       np.zeros_like(t)], 1)
    c = speech_coupling(_tone(np.full(2000, 0.3))[:-159], motion)
    assert c["frames"] == 2000 and c["blocks"] == 80
    assert c["angle_std_deg"][:2] == pytest.approx([2 / np.sqrt(2), 1 / np.sqrt(2)], rel=1e-3)
    vel = c["velocity_std_deg_s"]
    assert vel[0] == pytest.approx(2 * np.pi * 0.5 * 2 / np.sqrt(2), rel=0.01)
    assert vel[1] < 0.05 * 2 * np.pi * 8 / np.sqrt(2)  # 8 Hz is above the 5 Hz low-pass
    share = c["power_share_above_5hz_percent"]
    assert share[0] < 1.0 and share[1] > 99.0 and share[2] == 0.0
