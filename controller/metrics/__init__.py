"""Metrics: the paper's (Lu & Shimodaira 2019, Sec. 4; :mod:`.paper`) and how the motion
follows the speech, as people's heads do (``models/reference/speech_coupling.json``;
:mod:`.coupling`).

All motion arguments are (n, 3) rotation vectors at ``fs`` Hz; reference first, then
prediction.
"""

from __future__ import annotations

from headsync.controller.metrics.coupling import (
    BLOCK_FRAMES,
    LEVEL_FLOOR,
    LOWPASS_HZ,
    LOWPASS_ORDER,
    MIN_CORRELATION_BLOCKS,
    SPEAKING_PERCENTILE,
    SPEAKING_RANGE_DB,
    SPEECH_COUPLING_REFERENCE,
    angular_velocity_deg_s,
    block_means,
    frame_level_db,
    frame_loudness,
    loudness_speed_corr,
    lowpass_angles_deg,
    motion_speed_deg_s,
    motion_statistics,
    speaking_mask,
    speech_coupling,
    speech_coupling_from_loudness,
    speed_envelope_corr,
    stream_frame_loudness,
)
from headsync.controller.metrics.paper import (
    CHUNK_FRAMES,
    SPARC_WINDOW_S,
    angular_speed,
    evaluate,
    hf_power_share,
    local_cca,
    local_pearson,
    mse,
    normalised_mse,
    sparc,
    speaking_regions,
    symmetrised_kl,
    windowed_sparc,
)

__all__ = [
    "BLOCK_FRAMES",
    "CHUNK_FRAMES",
    "LEVEL_FLOOR",
    "LOWPASS_HZ",
    "LOWPASS_ORDER",
    "MIN_CORRELATION_BLOCKS",
    "SPARC_WINDOW_S",
    "SPEAKING_PERCENTILE",
    "SPEAKING_RANGE_DB",
    "SPEECH_COUPLING_REFERENCE",
    "angular_speed",
    "angular_velocity_deg_s",
    "block_means",
    "evaluate",
    "frame_level_db",
    "frame_loudness",
    "hf_power_share",
    "local_cca",
    "local_pearson",
    "loudness_speed_corr",
    "lowpass_angles_deg",
    "motion_speed_deg_s",
    "motion_statistics",
    "mse",
    "normalised_mse",
    "sparc",
    "speaking_mask",
    "speaking_regions",
    "speech_coupling",
    "speech_coupling_from_loudness",
    "speed_envelope_corr",
    "stream_frame_loudness",
    "symmetrised_kl",
    "windowed_sparc",
]
