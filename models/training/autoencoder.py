"""The post-filter: a feed-forward denoising autoencoder over 50-frame motion windows.

The paper's design (Lu & Shimodaira 2019, Sec. 2.1 and 4.1) is 150-3000-180-3000-150 with
ReLU hidden layers and a linear output, no input dropout layer, trained on clean motion with
noisy copies as input and the MSE normalised by the ground truth's variance as the loss,
Adam at lr 1e-4 with mini-batches. Beyond the paper this module offers

- a residual form: output = skip(base) + correction, where base is the input with
  dropout-masked frames (all three axes exactly at the raw zero pose) replaced by the mean
  and skip is a learnable linear map started at the identity, so the network learns a
  correction instead of re-synthesising the whole window;
- mixed-noise training: each example's input is drawn from frame dropout, Gaussian noise
  and the regressor's own errors (its prediction of the same frames);
- per-row loss weights, so a low-latency filter that keeps only rows near the window's
  end is trained for exactly those rows;
- a stillness term (``still_weight``): a window of one repeated pose must come out flat (at
  whatever level), because a shape the network gives every still window becomes,
  overlap-added every hop, a periodic wobble of a head that should be still;
- a low-pass form (``lowpass``): output = L(x) + r(x), where L is a fixed Gaussian smoother
  over the window (edge-normalised, dropped frames left out of every average: a normalised
  convolution) and r is a ReLU network whose last layer starts at zero. The model starts as
  the best-tuned linear filter (the sigma is tuned on Gaussian-noise validation windows of
  the rows the runtime keeps); its loss is taken relative to that start per noise kind (so
  the regressor's large, unpredictable errors do not drown the denoising kinds), and early
  stopping includes the start and refuses any epoch worse than it on a validation kind, so
  training can only keep or improve the linear filter. Dropped frames are filled by L's
  interpolation and refined by r. Both parts are in the exported graph (L as constants).

Everything works on normalised motion (per axis, training-split mean and std), the layout of
the ONNX model: x [N, window * 3], rows in time order, each (rx, ry, rz).
"""

from __future__ import annotations

import copy
import itertools
import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import nn

from headsync.controller.filters.fir import edge_normalised_gaussian_matrix
from headsync.models.training.data import WindowTable

log = logging.getLogger(__name__)

DROP_TOLERANCE = 1e-5  # normalised units; a dropped frame equals the raw zero pose exactly


@dataclass(frozen=True)
class AESpec:
    """An autoencoder design: encoder widths (mirrored by the decoder) and options."""

    encoder: tuple[int, ...] = (150, 3000, 180)
    residual: bool = False
    input_dropout: float = 0.0  # p of a dropout layer before the input layer (Table 1)
    noise_mix: tuple[tuple[str, float], ...] = (("dropout", 0.5), ("gaussian", 0.5))
    row_weights: tuple[float, ...] | None = None  # per window row; None = all equal
    still_weight: float = 0.0  # weight of the stillness term (0: the paper's loss alone)
    lowpass: bool = False  # output = fixed Gaussian low-pass + residual network (see module)
    lowpass_sigma: float | None = None  # frames; None = tuned by train_autoencoder
    label: str = "paper"

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths of the whole network: the encoder, then its mirror."""
        return self.encoder + tuple(reversed(self.encoder[:-1]))

    @property
    def architecture(self) -> str:
        """The widths as text, e.g. ``150-3000-180-3000-150``."""
        return "-".join(str(w) for w in self.widths)

    @property
    def window(self) -> int:
        """Frames per window (the input width is window * 3)."""
        return self.encoder[0] // 3

    @property
    def net_input_width(self) -> int:
        """Width of the network's first layer: the window, or with ``lowpass`` the masked
        window, its low-passed version and the per-frame keep mask side by side."""
        return self.encoder[0] * 2 + self.window if self.lowpass else self.encoder[0]

    def describe(self) -> str:
        """One-line description of the design and its training noise for the report."""
        mix = ", ".join(f"{k} {p:.2f}" for k, p in self.noise_mix)
        drop = f", input dropout {self.input_dropout:g}" if self.input_dropout else ""
        if self.still_weight:
            mix += f"; stillness term x{self.still_weight:g}"
        if self.lowpass:
            sigma = "tuned on Gaussian-noise validation" if self.lowpass_sigma is None \
                else f"{self.lowpass_sigma:g} frames"
            widths = (self.net_input_width, *self.widths[1:])
            return (f"fixed Gaussian low-pass (sigma {sigma}, edge-normalised in the window, "
                    "dropped frames left out of the averages) + residual ReLU network "
                    f"{'-'.join(map(str, widths))} (input: masked window, low-passed window, "
                    f"keep mask; last layer zero at the start){drop}; trained on noise mix "
                    f"({mix})")
        res = "true (learnable linear skip 150-150 from the input, dropped frames masked)" \
            if self.residual else "false"
        return (f"{self.architecture}, ReLU hidden, linear output, residual: {res}{drop}; "
                f"trained on noise mix ({mix})")

    def structure(self) -> dict:
        """The design as card data (``architecture_detail`` of the model card)."""
        out: dict = {"layers": list(self.widths), "hidden_activation": "relu",
                     "input_dropout": self.input_dropout}
        if self.lowpass:
            out.update(form="lowpass+residual", net_input=self.net_input_width,
                       lowpass={"kind": "gaussian", "sigma_frames": self.lowpass_sigma,
                                "edge_normalised": True, "dropped_frames_masked": True,
                                "drop_tolerance": DROP_TOLERANCE})
        else:
            out["form"] = "residual" if self.residual else "plain"
        return out


def gaussian_smoothing_matrix(window: int, sigma: float) -> np.ndarray:
    """The low-pass part's (window, window) float32 matrix: the runtime's
    :func:`~headsync.controller.filters.fir.edge_normalised_gaussian_matrix`."""
    return edge_normalised_gaussian_matrix(window, sigma).astype(np.float32)


def keep_mask(frames: torch.Tensor, drop_value: torch.Tensor) -> torch.Tensor:
    """(B, W, 1) 1.0 for real frames, 0.0 for dropped ones (all three axes exactly at the
    zero pose, which real motion never is)."""
    dist = (frames - drop_value).abs().amax(dim=2, keepdim=True)
    return (dist > DROP_TOLERANCE).to(frames.dtype)


# Weight every frame gets on top of its keep flag in the normalised convolution: negligible
# wherever a real frame is within reach (den ~ 1), the whole answer where none is (all
# dropped: the plain smoother, i.e. the zero pose the input shows).
_PLAIN_BLEND = 1e-6


class GaussianLowPass(nn.Module):
    """Fixed (not trained) Gaussian smoothing of flattened windows that skips dropped frames.

    ``L(x)_i = sum_j G_ij k_j x_j / sum_j G_ij k_j`` with keep flags k (a normalised
    convolution): with no frame dropped it is the edge-normalised smoother
    :func:`gaussian_smoothing_matrix`; a dropped frame is interpolated from its real
    neighbours instead of dragging the average to the zero pose. ``k`` gets
    :data:`_PLAIN_BLEND` added, so where no real frame is within reach the plain smoother
    is used. A frame counts as dropped when the L1 distance of its three axes to the zero
    pose is at most :data:`DROP_TOLERANCE` (real motion is never that close).

    It works on the flat (B, W * 3) layout with (W * 3)-wide matrices, so the exported graph
    is a few matrix products and no reshapes: it runs 50 times a second in the low-latency
    layout, where every onnxruntime node costs a few microseconds.
    """

    kernel: torch.Tensor  # registered buffers (see __init__)
    frame_sum: torch.Tensor
    frame_spread: torch.Tensor
    drop_flat: torch.Tensor

    def __init__(self, window: int, sigma: float, drop_value: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        self.window = window
        self.sigma = float(sigma)
        g = torch.from_numpy(gaussian_smoothing_matrix(window, sigma))
        # row-vector form: flat_out = flat_in @ kernel, each axis smoothed on its own
        self.register_buffer("kernel", torch.kron(g, torch.eye(3)).T.contiguous())
        spread = torch.kron(torch.eye(window), torch.ones(1, 3))  # (W, W*3): frame -> axes
        self.register_buffer("frame_sum", spread.T.contiguous())  # (W*3, W)
        self.register_buffer("frame_spread", spread)
        dv = torch.as_tensor(drop_value, dtype=torch.float32).reshape(3)
        self.register_buffer("drop_flat", dv.repeat(window))

    def keep(self, x: torch.Tensor) -> torch.Tensor:
        """(B, W) 1.0 for real frames of flat windows x, 0.0 for dropped ones."""
        dist = (x - self.drop_flat).abs() @ self.frame_sum
        return (dist > DROP_TOLERANCE).to(x.dtype)

    def weights(self, keep: torch.Tensor) -> torch.Tensor:
        """(B, W * 3) per-value weights of the normalised convolution from the keep flags."""
        return keep @ self.frame_spread + _PLAIN_BLEND

    def smooth(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Low-passed flat windows (B, W * 3) given :meth:`weights`."""
        return ((x * weights) @ self.kernel) / (weights @ self.kernel)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Low-pass flat windows (B, W * 3), dropped frames detected from the input itself."""
        return self.smooth(x, self.weights(self.keep(x)))


class DenoisingAE(nn.Module):
    """Feed-forward autoencoder on flattened windows: plain, residual, or low-pass + residual.

    Args:
        spec: the design; with ``lowpass`` its ``lowpass_sigma`` must be set (training tunes
            it before building the model, :func:`tune_lowpass_sigma`).
        drop_value: the normalised zero pose, what a dropped frame looks like.
    """

    drop_value: torch.Tensor  # a registered buffer (see __init__)

    def __init__(self, spec: AESpec, drop_value: np.ndarray) -> None:
        super().__init__()
        self.spec = spec
        widths = spec.widths
        if widths[0] != widths[-1] or widths[0] % 3:
            raise ValueError(f"input width {widths[0]} must be window * 3 and match the output")
        self.window = widths[0] // 3
        self.net = _mlp((spec.net_input_width, *widths[1:]), spec.input_dropout)
        # the normalised value of the raw zero pose: what a dropped frame looks like
        self.register_buffer("drop_value", torch.as_tensor(drop_value, dtype=torch.float32))
        self.skip: nn.Linear | None = None
        self.lowpass: GaussianLowPass | None = None
        if spec.lowpass:
            if spec.lowpass_sigma is None:
                raise ValueError("a low-pass design needs lowpass_sigma (tune_lowpass_sigma)")
            self.lowpass = GaussianLowPass(self.window, spec.lowpass_sigma, drop_value)
            # zero last layer: the model starts as exactly the low-pass filter
            _zero_last_layer(self.net)
        elif spec.residual:
            # A learnable linear skip path, started at the identity, with the network's last
            # layer at zero: training starts from "output = input" and the skip can become
            # the best linear smoother quickly (a convex part of the problem) while the
            # nonlinear path learns what no linear filter can (inpainting, motion shapes).
            self.skip = nn.Linear(widths[0], widths[0])
            with torch.no_grad():
                self.skip.weight.copy_(torch.eye(widths[0]))
                self.skip.bias.zero_()
            _zero_last_layer(self.net)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Denoise flattened windows (B, window * 3) into windows of the same shape."""
        if self.lowpass is not None:
            return self._lowpass_forward(x)
        y = self.net(x)
        if not self.spec.residual:
            return y
        if self.skip is None:  # __init__ makes the skip path for every residual spec
            raise RuntimeError("residual DenoisingAE has no skip layer")
        frames = x.reshape(x.shape[0], self.window, 3)
        base = (frames * keep_mask(frames, self.drop_value)).reshape(x.shape[0], -1)
        return self.skip(base) + y

    def _lowpass_forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.lowpass is None:
            raise RuntimeError("_lowpass_forward needs the low-pass part")
        keep = self.lowpass.keep(x)
        weights = self.lowpass.weights(keep)
        masked = x * weights  # dropped frames at (almost exactly) 0
        base = (masked @ self.lowpass.kernel) / (weights @ self.lowpass.kernel)
        # the network sees which frames are real: a dropped frame's value is the zero pose,
        # a legitimate pose, so without the flags it could only guess
        return base + self.net(torch.cat([masked, base, keep], dim=1))


def _mlp(widths: tuple[int, ...], input_dropout: float) -> nn.Sequential:
    """Linear layers of ``widths`` with ReLU between them and a linear output."""
    layers: list[nn.Module] = []
    if input_dropout > 0:
        layers.append(nn.Dropout(input_dropout))
    for i, (a, b) in enumerate(itertools.pairwise(widths)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _zero_last_layer(net: nn.Sequential) -> None:
    last = [m for m in net if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


def count_parameters(model: nn.Module) -> int:
    """Total number of parameters of ``model``."""
    return int(sum(p.numel() for p in model.parameters()))


# --- noise, in normalised units, on batches of windows (B, window, 3) -----------------------


def torch_dropout(clean: torch.Tensor, drop_value: torch.Tensor, gen: torch.Generator,
                  rate: float = 0.5) -> torch.Tensor:
    """The paper's frame dropout: round(rate * window) random frames of each window set to
    the zero pose in all three axes (as controller.noise.dropout_noise does on raw data)."""
    b, w, _ = clean.shape
    k = round(rate * w)
    order = torch.rand(b, w, generator=gen).argsort(dim=1)
    mask = torch.zeros(b, w, dtype=torch.bool)
    mask.scatter_(1, order[:, :k], True)
    out = clean.clone()
    out[mask] = drop_value
    return out


def torch_gaussian(clean: torch.Tensor, gen: torch.Generator, sigma: float = 0.2
                   ) -> torch.Tensor:
    """Additive N(0, sigma) on normalised data (the paper's Gaussian noise)."""
    return clean + sigma * torch.randn(clean.shape, generator=gen)


def make_noisy(kind: str, clean: torch.Tensor, pred: torch.Tensor | None,
               drop_value: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Noisy input of one kind: "dropout", "gaussian", "regressor" or "clean"."""
    if kind == "dropout":
        return torch_dropout(clean, drop_value, gen)
    if kind == "gaussian":
        return torch_gaussian(clean, gen)
    if kind == "regressor":
        if pred is None:
            raise ValueError("regressor noise needs the regressor's predictions")
        return pred
    if kind == "clean":
        return clean
    raise ValueError(f"unknown noise kind {kind!r}")


def mixed_batch_kinds(spec: AESpec, table: WindowTable, idx: np.ndarray,
                      drop_value: torch.Tensor, gen: torch.Generator
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(noisy, clean, kind) for windows ``idx``: flattened windows and each example's index
    into ``spec.noise_mix``, the kind drawn from the mix."""
    clean = torch.from_numpy(table.clean_windows(idx))
    kinds = [k for k, _ in spec.noise_mix]
    probs = torch.tensor([p for _, p in spec.noise_mix], dtype=torch.float64)
    choice = torch.multinomial(probs / probs.sum(), len(idx), replacement=True, generator=gen)
    noisy = torch.empty_like(clean)
    for j, kind in enumerate(kinds):
        sel = (choice == j).nonzero().flatten()
        if len(sel) == 0:
            continue
        pred = (torch.from_numpy(table.pred_windows(idx[sel.numpy()]))
                if kind == "regressor" else None)
        noisy[sel] = make_noisy(kind, clean[sel], pred, drop_value, gen)
    b = len(idx)
    return noisy.reshape(b, -1), clean.reshape(b, -1), choice


def mixed_batch(spec: AESpec, table: WindowTable, idx: np.ndarray, drop_value: torch.Tensor,
                gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(noisy, clean) flattened windows; each example's noise kind drawn from the mix."""
    noisy, clean, _ = mixed_batch_kinds(spec, table, idx, drop_value, gen)
    return noisy, clean


@dataclass
class FixedSet:
    """A fixed evaluation set of one noise kind: noisy and clean flattened windows."""

    kind: str
    noisy: torch.Tensor
    clean: torch.Tensor


def fixed_sets(table: WindowTable, kinds: list[str], drop_value: np.ndarray, hop: int,
               seed: int, max_windows: int | None = None) -> list[FixedSet]:
    """Deterministic evaluation sets (one per noise kind) of windows every ``hop`` frames."""
    gen = torch.Generator().manual_seed(seed)
    idx = table.grid(hop)
    if max_windows is not None and len(idx) > max_windows:
        idx = idx[np.linspace(0, len(idx) - 1, max_windows).astype(int)]
    clean = torch.from_numpy(table.clean_windows(idx))
    dv = torch.as_tensor(drop_value, dtype=torch.float32)
    out = []
    for kind in kinds:
        if kind == "regressor" and table.pred is None:
            continue
        pred = torch.from_numpy(table.pred_windows(idx)) if kind == "regressor" else None
        noisy = make_noisy(kind, clean, pred, dv, gen)
        out.append(FixedSet(kind, noisy.reshape(len(idx), -1), clean.reshape(len(idx), -1)))
    return out


STILL_SHARE = 0.125  # still windows added per batch, as a share of the batch
# A 0.1 degree wobble is ~1e-3 of the motion's variance, invisible in the denoising loss, so
# the stillness term needs a large weight to matter (at 1 the residual design kept a 0.5 deg
# wobble; at 30 about 0.1 deg, like the paper's design, for 0.001 more validation nMSE).
STILL_WEIGHT = 30.0


def still_windows(table: WindowTable, n: int, rng: np.random.Generator) -> torch.Tensor:
    """``n`` flattened windows that each repeat one training pose (normalised)."""
    poses = table.clean_windows(rng.integers(0, len(table), n))[:, 0, :]
    return torch.from_numpy(np.repeat(poses[:, None, :], table.window, axis=1)).reshape(n, -1)


def stillness_loss(model: nn.Module, still: torch.Tensor, inv_var: torch.Tensor) -> torch.Tensor:
    """Normalised variance of the model's output over the rows of still windows."""
    y = model(still).reshape(still.shape[0], -1, 3)
    return (((y - y.mean(dim=1, keepdim=True)) ** 2) * inv_var).mean()


def normalised_loss(y: torch.Tensor, target: torch.Tensor, inv_var: torch.Tensor,
                    row_weights: torch.Tensor | None,
                    example_weights: torch.Tensor | None = None) -> torch.Tensor:
    """MSE normalised by the ground truth's per-axis variance (training split), optionally
    weighted per window row (weights normalised to mean 1) and per example."""
    b = y.shape[0]
    err = ((y - target).reshape(b, -1, 3) ** 2) * inv_var
    if row_weights is not None:
        err = err * row_weights[None, :, None]
    if example_weights is None:
        return err.mean()
    return (err.mean(dim=(1, 2)) * example_weights).mean()


@torch.no_grad()
def evaluate_sets(model: nn.Module, sets: list[FixedSet], inv_var: torch.Tensor,
                  row_weights: torch.Tensor | None = None, batch: int = 2048
                  ) -> dict[str, float]:
    """Normalised MSE of the model on each fixed set."""
    model.eval()
    out = {}
    for s in sets:
        total, n = 0.0, 0
        for i in range(0, len(s.noisy), batch):
            y = model(s.noisy[i:i + batch])
            total += float(normalised_loss(y, s.clean[i:i + batch], inv_var, row_weights)) * len(y)
            n += len(y)
        out[s.kind] = total / max(n, 1)
    return out


# Low-pass sigmas tried (frames): 0.5 .. 20 in steps of about 10 %; the best Gaussian on the
# synthetic corpus' Gaussian noise sits near 3.7 frames, the low-latency rows' near 2.
SIGMA_GRID = tuple(float(v) for v in np.round(np.geomspace(0.5, 20.0, 40), 3))


def scored_rows(window: int, row_weights: tuple[float, ...] | None) -> np.ndarray:
    """The window rows a design is judged on: all, or those of the largest loss weight (the
    rows a low-latency runtime keeps)."""
    if row_weights is None:
        return np.arange(window)
    w = np.asarray(row_weights, dtype=float)
    return np.flatnonzero(w >= w.max())


@torch.no_grad()
def tune_lowpass_sigma(noisy_set: FixedSet, drop_value: np.ndarray, inv_var: torch.Tensor,
                       window: int, rows: np.ndarray, grid: tuple[float, ...] = SIGMA_GRID
                       ) -> tuple[float, dict[float, float]]:
    """The Gaussian low-pass sigma with the lowest normalised MSE on ``rows`` of a
    validation set (Gaussian-noise windows: the noise a linear smoother is made for).

    Rows are weighted as the runtime's overlap-add weighs the kept rows (a Hann shape over
    them, :func:`~headsync.controller.filters.autoencoder.overlap_weights`), so the rows
    near the window's edges, whose average is one-sided and noisier, count as little as
    they do in the filter's output.

    Returns:
        ``(best sigma, {sigma: weighted nMSE})``.
    """
    from headsync.controller.filters.autoencoder import overlap_weights

    w = torch.from_numpy(overlap_weights(len(rows))).float()
    w = (w / w.mean())[None, :, None]
    clean = noisy_set.clean.reshape(-1, window, 3)[:, rows]
    scores = {}
    for sigma in grid:
        y = GaussianLowPass(window, sigma, drop_value)(noisy_set.noisy)
        err = (y.reshape(-1, window, 3)[:, rows] - clean) ** 2
        scores[sigma] = float((err * inv_var * w).mean())
    return min(scores, key=scores.__getitem__), scores


def resolve_lowpass(spec: AESpec, val_sets: list[FixedSet], drop_value: np.ndarray,
                    inv_var: torch.Tensor) -> AESpec:
    """``spec`` with its low-pass sigma tuned on the Gaussian-noise validation set when the
    design has a low-pass part and no sigma yet; otherwise ``spec`` unchanged.

    Raises:
        ValueError: a sigma is to be tuned but no Gaussian-noise validation set is given.
    """
    if not spec.lowpass or spec.lowpass_sigma is not None:
        return spec
    gauss = [s for s in val_sets if s.kind == "gaussian"]
    if not gauss:
        raise ValueError(f"{spec.label}: tuning the low-pass sigma needs a 'gaussian' "
                         "validation set")
    rows = scored_rows(spec.window, spec.row_weights)
    sigma, scores = tune_lowpass_sigma(gauss[0], drop_value, inv_var, spec.window, rows)
    log.info("AE %s: low-pass sigma %.3g frames (validation nMSE %.5f on rows %d..%d)",
             spec.label, sigma, scores[sigma], rows[0], rows[-1])
    return replace(spec, lowpass_sigma=sigma)


@dataclass
class Budget:
    """How long a training run may go: epochs, wall time and early-stopping patience."""

    max_epochs: int = 30
    max_seconds: float = 300.0
    patience: int = 4
    batch_size: int = 128
    lr: float = 1e-4
    examples_per_epoch: int | None = None  # None = one pass over all windows


@dataclass
class TrainResult:
    """A trained model with its per-epoch history and early-stopping outcome.

    ``history[i]`` is epoch ``i + 1``; ``initial`` the validation record of the untrained
    model (epoch 0) when it was scored, which a design that starts as a useful filter (the
    low-pass one) can win with: then ``best_epoch`` is 0.
    """

    model: nn.Module
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    best_val: float = float("inf")
    seconds: float = 0.0
    stopped: str = ""
    initial: dict | None = None

    def best_record(self) -> dict:
        """The validation record of the epoch whose weights the model holds."""
        if self.best_epoch == 0:
            return dict(self.initial or {})
        return dict(self.history[self.best_epoch - 1])


def finish_training(result: TrainResult, model: nn.Module, best_state: dict, bar, t0: float,
                    label: str) -> TrainResult:
    """End of a training loop: close the progress bar, restore the best epoch's weights,
    record the time and log the outcome."""
    if bar is not None:
        bar.close()
    model.load_state_dict(best_state)
    model.eval()
    result.seconds = time.perf_counter() - t0
    log.info("%s: best val %.4f at epoch %d (%s, %.0f s)", label, result.best_val,
             result.best_epoch, result.stopped, result.seconds)
    return result


# How much worse than the linear start (relative) a low-pass design may get on one validation
# noise kind while it gains on the others. On the regressor's own output the start is already
# near what any filter reaches (the errors are what the speech does not determine), and
# training on the other kinds moves it by about 0.1 %, as much as the validation set's noise;
# 0.5 % keeps that from vetoing a 30 % gain on dropout, while a real loss is still refused.
START_TOLERANCE = 0.005


class _EpochChoice:
    """Which epoch's weights to keep: the paper's rule, or the low-pass design's.

    Paper rule: the lowest mean validation nMSE over the kinds. Low-pass rule: the start
    (the tuned linear filter, epoch 0) competes, each kind is scored relative to the start
    and an epoch more than :data:`START_TOLERANCE` worse than the start on any kind is not
    eligible, so the model kept is never (beyond that) worse than the linear filter on any
    validation noise kind; among eligible epochs the lowest mean relative score wins.
    """

    def __init__(self, start: dict[str, float] | None) -> None:
        self.start = start
        self.best_key = float("inf")

    def key(self, scores: dict[str, float]) -> float:
        """The score an epoch is ranked by (lower is better; inf = not eligible)."""
        if self.start is None:
            return float(np.mean(list(scores.values())))
        ratios = [v / max(self.start[k], 1e-12) for k, v in scores.items()]
        return float(np.mean(ratios)) if max(ratios) <= 1.0 + START_TOLERANCE \
            else float("inf")

    def better(self, scores: dict[str, float]) -> bool:
        """Record ``scores`` and say whether they beat every epoch before."""
        key = self.key(scores)
        if key < self.best_key - 1e-6 * (1.0 if self.start is None else 0.01):
            self.best_key = key
            return True
        return False


def _kind_scales(spec: AESpec, start: dict[str, float] | None) -> torch.Tensor | None:
    """Per-kind loss weights of the mix: 1 / the start's validation nMSE on that kind.

    Without them the regressor's errors (nMSE ~0.5, unpredictable from its output) are 100x
    the denoising errors (~0.005) and the network spends itself on them, which is how the
    mixed design ended up 3.7x worse than a Gaussian filter on Gaussian noise. Relative to
    the linear start, a 1 % gain counts the same on every kind. ``None`` (plain loss) for
    designs without a low-pass start.
    """
    if start is None:
        return None
    known = [v for v in start.values() if v > 0]
    fallback = 1.0 / float(np.mean(known)) if known else 1.0
    return torch.tensor([1.0 / start[k] if start.get(k, 0) > 0 else fallback
                         for k, _ in spec.noise_mix], dtype=torch.float32)


@dataclass
class _Loop:
    """What one training epoch needs besides the model."""

    spec: AESpec
    train: WindowTable
    opt: torch.optim.Optimizer
    inv_var: torch.Tensor
    row_weights: torch.Tensor | None
    kind_scales: torch.Tensor | None
    drop_value: torch.Tensor
    rng: np.random.Generator
    gen: torch.Generator


def _train_epoch(model: nn.Module, loop: _Loop, budget: Budget) -> float:
    """One epoch of Adam steps on mixed-noise batches; the mean training loss."""
    model.train()
    spec, train = loop.spec, loop.train
    n_ex = budget.examples_per_epoch or len(train)
    order = loop.rng.choice(len(train), size=n_ex, replace=n_ex > len(train))
    running = 0.0
    for i in range(0, n_ex, budget.batch_size):
        idx = order[i:i + budget.batch_size]
        noisy, clean, kind = mixed_batch_kinds(spec, train, idx, loop.drop_value, loop.gen)
        ex_w = None if loop.kind_scales is None else loop.kind_scales[kind]
        loop.opt.zero_grad()
        loss = normalised_loss(model(noisy), clean, loop.inv_var, loop.row_weights, ex_w)
        if spec.still_weight:
            still = still_windows(train, max(1, round(STILL_SHARE * len(idx))), loop.rng)
            loss = loss + spec.still_weight * stillness_loss(model, still, loop.inv_var)
        loss.backward()
        loop.opt.step()
        running += loss.item() * len(idx)
    return running / n_ex


def _record(epoch: int, train_loss: float, scores: dict[str, float]) -> dict:
    return {"epoch": epoch, "train_loss": train_loss,
            "val": float(np.mean(list(scores.values()))),
            **{f"val_{k}": v for k, v in scores.items()}}


def train_autoencoder(spec: AESpec, train: WindowTable, val_sets: list[FixedSet],
                      drop_value: np.ndarray, budget: Budget, seed: int = 0,
                      progress: bool = False, select_on: list[str] | None = None
                      ) -> TrainResult:
    """Train one autoencoder with Adam and early stopping on the validation sets.

    The validation score is the mean normalised MSE over the sets whose kind appears in
    ``select_on`` (default: the kinds of the training mix). The model of the best epoch is
    returned. A low-pass design gets its sigma tuned first (:func:`resolve_lowpass`; the
    returned ``model.spec`` holds it), trains on losses relative to its linear start per
    noise kind (:func:`_kind_scales`) and keeps the best epoch that is nowhere worse than
    that start, the start included (:class:`_EpochChoice`).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    inv_var = torch.from_numpy(1.0 / np.maximum(train.clean.var(axis=0), 1e-8)).float()
    spec = resolve_lowpass(spec, val_sets, drop_value, inv_var)
    model = DenoisingAE(spec, drop_value)
    weights = None
    if spec.row_weights is not None:
        w = torch.tensor(spec.row_weights, dtype=torch.float32)
        weights = w / w.mean()
    kinds = select_on or [k for k, _ in spec.noise_mix if k != "clean"]
    sets = [s for s in val_sets if s.kind in kinds]
    result = TrainResult(model=model)
    best_state = copy.deepcopy(model.state_dict())
    start = None
    if spec.lowpass:
        start = evaluate_sets(model, sets, inv_var, weights)
        result.initial = _record(0, float("nan"), start)
        result.best_val = result.initial["val"]
    choice = _EpochChoice(start)
    if start is not None:
        choice.better(start)
    loop = _Loop(spec, train, torch.optim.Adam(model.parameters(), lr=budget.lr), inv_var,
                 weights, _kind_scales(spec, start),
                 torch.as_tensor(drop_value, dtype=torch.float32), rng, gen)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget.max_epochs, desc=f"AE {spec.label}", unit="epoch", leave=False)
    bad = 0
    for epoch in range(1, budget.max_epochs + 1):
        train_loss = _train_epoch(model, loop, budget)
        scores = evaluate_sets(model, sets, inv_var, weights)
        result.history.append(_record(epoch, train_loss, scores))
        if choice.better(scores):
            result.best_val, result.best_epoch, bad = result.history[-1]["val"], epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        elapsed = time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val=f"{result.history[-1]['val']:.4f}",
                            best=f"{result.best_val:.4f}")
        if bad >= budget.patience:
            result.stopped = f"early stop (no gain for {budget.patience} epochs)"
            break
        if elapsed > budget.max_seconds:
            result.stopped = f"time budget {budget.max_seconds:.0f} s"
            break
    else:
        result.stopped = f"max epochs {budget.max_epochs}"
    return finish_training(result, model, best_state, bar, t0, f"AE {spec.label}")


def low_latency_row_weights(window: int, keep_start: int, keep_stop: int,
                            outside: float = 0.1) -> tuple[float, ...]:
    """Loss weights that train a filter for the rows a low-latency runtime keeps."""
    return tuple(1.0 if keep_start <= r < keep_stop else outside for r in range(window))
