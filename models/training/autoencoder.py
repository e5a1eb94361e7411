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
  overlap-added every hop, a periodic wobble of a head that should be still.

Everything works on normalised motion (per axis, training-split mean and std), the layout of
the ONNX model: x [N, window * 3], rows in time order, each (rx, ry, rz).
"""

from __future__ import annotations

import copy
import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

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
    label: str = "paper"

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths of the whole network: the encoder, then its mirror."""
        return self.encoder + tuple(reversed(self.encoder[:-1]))

    @property
    def architecture(self) -> str:
        """The widths as text, e.g. ``150-3000-180-3000-150``."""
        return "-".join(str(w) for w in self.widths)

    def describe(self) -> str:
        """One-line description of the design and its training noise for the report."""
        mix = ", ".join(f"{k} {p:.2f}" for k, p in self.noise_mix)
        drop = f", input dropout {self.input_dropout:g}" if self.input_dropout else ""
        if self.still_weight:
            mix += f"; stillness term x{self.still_weight:g}"
        res = "true (learnable linear skip 150-150 from the input, dropped frames masked)" \
            if self.residual else "false"
        return (f"{self.architecture}, ReLU hidden, linear output, residual: {res}{drop}; "
                f"trained on noise mix ({mix})")


class DenoisingAE(nn.Module):
    """Feed-forward autoencoder on flattened windows, optionally residual."""

    drop_value: torch.Tensor  # a registered buffer (see __init__)

    def __init__(self, spec: AESpec, drop_value: np.ndarray) -> None:
        super().__init__()
        self.spec = spec
        widths = spec.widths
        if widths[0] != widths[-1] or widths[0] % 3:
            raise ValueError(f"input width {widths[0]} must be window * 3 and match the output")
        self.window = widths[0] // 3
        layers: list[nn.Module] = []
        if spec.input_dropout > 0:
            layers.append(nn.Dropout(spec.input_dropout))
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)
        # the normalised value of the raw zero pose: what a dropped frame looks like
        self.register_buffer("drop_value", torch.as_tensor(drop_value, dtype=torch.float32))
        self.skip: nn.Linear | None = None
        if spec.residual:
            # A learnable linear skip path, started at the identity, with the network's last
            # layer at zero: training starts from "output = input" and the skip can become
            # the best linear smoother quickly (a convex part of the problem) while the
            # nonlinear path learns what no linear filter can (inpainting, motion shapes).
            self.skip = nn.Linear(widths[0], widths[0])
            with torch.no_grad():
                self.skip.weight.copy_(torch.eye(widths[0]))
                self.skip.bias.zero_()
            last = [m for m in self.net if isinstance(m, nn.Linear)][-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Denoise flattened windows (B, window * 3) into windows of the same shape."""
        y = self.net(x)
        if not self.spec.residual:
            return y
        if self.skip is None:  # __init__ makes the skip path for every residual spec
            raise RuntimeError("residual DenoisingAE has no skip layer")
        frames = x.reshape(x.shape[0], self.window, 3)
        # a frame is "dropped" when all three axes sit exactly at the zero pose
        dist = (frames - self.drop_value).abs().amax(dim=2, keepdim=True)
        keep = (dist > DROP_TOLERANCE).to(x.dtype)
        base = (frames * keep).reshape(x.shape[0], -1)
        return self.skip(base) + y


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


def mixed_batch(spec: AESpec, table: WindowTable, idx: np.ndarray, drop_value: torch.Tensor,
                gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(noisy, clean) flattened windows; each example's noise kind drawn from the mix."""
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
    return noisy.reshape(b, -1), clean.reshape(b, -1)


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
                    row_weights: torch.Tensor | None) -> torch.Tensor:
    """MSE normalised by the ground truth's per-axis variance (training split), optionally
    weighted per window row (weights normalised to mean 1)."""
    b = y.shape[0]
    err = ((y - target).reshape(b, -1, 3) ** 2) * inv_var
    if row_weights is not None:
        err = err * row_weights[None, :, None]
    return err.mean()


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
    """A trained autoencoder with its per-epoch history and early-stopping outcome."""
    model: nn.Module
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    best_val: float = float("inf")
    seconds: float = 0.0
    stopped: str = ""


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


def train_autoencoder(spec: AESpec, train: WindowTable, val_sets: list[FixedSet],
                      drop_value: np.ndarray, budget: Budget, seed: int = 0,
                      progress: bool = False, select_on: list[str] | None = None
                      ) -> TrainResult:
    """Train one autoencoder with Adam and early stopping on the validation sets.

    The validation score is the mean normalised MSE over the sets whose kind appears in
    ``select_on`` (default: the kinds of the training mix). The model of the best epoch is
    returned.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    model = DenoisingAE(spec, drop_value)
    opt = torch.optim.Adam(model.parameters(), lr=budget.lr)
    inv_var = torch.from_numpy(1.0 / np.maximum(train.clean.var(axis=0), 1e-8)).float()
    weights = None
    if spec.row_weights is not None:
        w = torch.tensor(spec.row_weights, dtype=torch.float32)
        weights = w / w.mean()
    dv = torch.as_tensor(drop_value, dtype=torch.float32)
    kinds = select_on or [k for k, _ in spec.noise_mix if k != "clean"]
    sets = [s for s in val_sets if s.kind in kinds]
    n_ex = budget.examples_per_epoch or len(train)
    result = TrainResult(model=model)
    best_state = copy.deepcopy(model.state_dict())
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget.max_epochs, desc=f"AE {spec.label}", unit="epoch", leave=False)
    bad = 0
    for epoch in range(1, budget.max_epochs + 1):
        model.train()
        order = rng.choice(len(train), size=n_ex, replace=n_ex > len(train))
        running = 0.0
        for i in range(0, n_ex, budget.batch_size):
            idx = order[i:i + budget.batch_size]
            noisy, clean = mixed_batch(spec, train, idx, dv, gen)
            opt.zero_grad()
            loss = normalised_loss(model(noisy), clean, inv_var, weights)
            if spec.still_weight:
                still = still_windows(train, max(1, round(STILL_SHARE * len(idx))), rng)
                loss = loss + spec.still_weight * stillness_loss(model, still, inv_var)
            loss.backward()
            opt.step()
            running += loss.item() * len(idx)
        scores = evaluate_sets(model, sets, inv_var, weights)
        val = float(np.mean(list(scores.values())))
        result.history.append({"epoch": epoch, "train_loss": running / n_ex, "val": val,
                               **{f"val_{k}": v for k, v in scores.items()}})
        if val < result.best_val - 1e-6:
            result.best_val, result.best_epoch, bad = val, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        elapsed = time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val=f"{val:.4f}", best=f"{result.best_val:.4f}")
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
