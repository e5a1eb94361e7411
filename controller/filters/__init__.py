"""Motion filters behind one interface, chosen by name (``filter.method`` in the config).

Every filter is a streaming stage (``push``/``flush``/``latency_frames``) with an ``offline``
twin. ``make_filter`` builds one from the config; the autoencoder loads its ONNX model.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

from headsync.controller.filters.fir import FirFilter, gaussian, moving_average, savitzky_golay
from headsync.controller.filters.one_euro import Identity, OneEuroFilter

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig
    from headsync.controller.stream import Stage


def _mva(cfg: PipelineConfig, mode: str) -> Stage:
    return moving_average(cfg.filter.mva.window)


def _gaussian(cfg: PipelineConfig, mode: str) -> Stage:
    return gaussian(cfg.filter.gaussian.sigma, cfg.filter.gaussian.truncate)


def _savgol(cfg: PipelineConfig, mode: str) -> Stage:
    return savitzky_golay(cfg.filter.savgol.window, cfg.filter.savgol.order)


def _one_euro(cfg: PipelineConfig, mode: str) -> Stage:
    p = cfg.filter.one_euro
    return OneEuroFilter(p.min_cutoff_hz, p.beta, p.d_cutoff_hz, cfg.runtime.control_rate_hz)


def _identity(cfg: PipelineConfig, mode: str) -> Stage:
    return Identity()


def _autoencoder(cfg: PipelineConfig, mode: str) -> Stage:
    module = importlib.import_module("headsync.controller.filters.autoencoder")
    return module.AutoencoderFilter.from_config(cfg, mode)


FILTERS: dict[str, Callable[[PipelineConfig, str], Stage]] = {
    "ae": _autoencoder,
    "mva": _mva,
    "gaussian": _gaussian,
    "savgol": _savgol,
    "one_euro": _one_euro,
    "none": _identity,
}


def make_filter(cfg: PipelineConfig, method: str | None = None, mode: str | None = None
                ) -> Stage:
    """The motion filter named ``method`` (default ``cfg.filter.method``) for ``mode``."""
    method = method or cfg.filter.method
    if method not in FILTERS:
        from headsync.core.errors import InputError

        raise InputError(f"unknown filter {method!r} (choose from {', '.join(FILTERS)})")
    return FILTERS[method](cfg, mode or cfg.mode)


__all__ = ["FILTERS", "FirFilter", "Identity", "OneEuroFilter", "gaussian", "make_filter",
           "moving_average", "savitzky_golay"]
