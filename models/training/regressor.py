"""The speech -> head-motion regressor: stacked MFCC frames -> one rotation-vector frame.

Input layout (the ONNX model's x): [N, (past + 1 + future) * n_mfcc], frames in time order
t - past ... t + future, each frame's coefficients normalised per coefficient. Output y:
[N, 3] normalised motion. Two families are compared on validation:

- ``mlp``: fully connected ReLU layers with dropout over the flattened context;
- ``conv``: a small 1-D convolution over time (channels = MFCC coefficients), strided to
  shrink the context, then a fully connected head. It shares weights across time, which
  suits a context where the same acoustic event can sit at any offset.
"""

from __future__ import annotations

import copy
import itertools
import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from headsync.models.training.autoencoder import Budget, TrainResult, finish_training
from headsync.models.training.data import FrameTable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RegSpec:
    """A regressor design."""

    kind: str = "mlp"  # "mlp" or "conv"
    hidden: tuple[int, ...] = (512, 512)
    dropout: float = 0.2
    channels: int = 64  # conv only
    past: int = 25
    future: int = 25
    label: str = "mlp-512x2"
    activity: bool = True  # a 4th output: the motion activity (controller/gestures.py)

    @property
    def outputs(self) -> int:
        """Output width: the rotation vector, and the activity when the spec has it."""
        return 3 + int(self.activity)

    def macs_per_frame(self, n_mfcc: int = 13) -> int:
        """Multiply-accumulates per output frame: what ``headsync predict`` pays per 10 ms."""
        ctx = self.past + 1 + self.future
        if self.kind == "mlp":
            dims = (ctx * n_mfcc, *self.hidden, self.outputs)
            return sum(a * b for a, b in itertools.pairwise(dims))
        macs, length, width = 0, ctx, n_mfcc
        for _ in range(3):  # 3 x Conv1d(channels, k=5, stride 2)
            length = (length - 5) // 2 + 1
            macs += length * self.channels * width * 5
            width = self.channels
        dims = (length * self.channels, *self.hidden, self.outputs)
        return macs + sum(a * b for a, b in itertools.pairwise(dims))

    def describe(self, n_mfcc: int = 13) -> str:
        """One-line description of the architecture for the report."""
        ctx = self.past + 1 + self.future
        if self.kind == "mlp":
            widths = "-".join(str(w) for w in (ctx * n_mfcc, *self.hidden, self.outputs))
            return f"MLP {widths}, ReLU, dropout {self.dropout:g}"
        return (f"1-D conv over {ctx} frames: 3 x Conv1d({self.channels}, k=5, stride 2), ReLU, "
                f"then MLP {'-'.join(str(w) for w in self.hidden)}-{self.outputs}, dropout "
                f"{self.dropout:g}")


class FrameRegressor(nn.Module):
    """MLP or 1-D conv regressor on a flattened MFCC context."""

    def __init__(self, spec: RegSpec, n_mfcc: int) -> None:
        super().__init__()
        self.spec = spec
        self.n_mfcc = n_mfcc
        self.context = spec.past + 1 + spec.future
        if spec.kind == "mlp":
            dims = (self.context * n_mfcc, *spec.hidden)
            layers: list[nn.Module] = []
            for a, b in itertools.pairwise(dims):
                layers += [nn.Linear(a, b), nn.ReLU(), nn.Dropout(spec.dropout)]
            layers.append(nn.Linear(dims[-1], spec.outputs))
            self.conv = None
            self.head = nn.Sequential(*layers)
        elif spec.kind == "conv":
            c = spec.channels
            self.conv = nn.Sequential(
                nn.Conv1d(n_mfcc, c, 5, stride=2), nn.ReLU(),
                nn.Conv1d(c, c, 5, stride=2), nn.ReLU(),
                nn.Conv1d(c, c, 5, stride=2), nn.ReLU())
            with torch.no_grad():
                flat = self.conv(torch.zeros(1, n_mfcc, self.context)).numel()
            dims = (flat, *spec.hidden)
            layers = [nn.Dropout(spec.dropout)]
            for a, b in itertools.pairwise(dims):
                layers += [nn.Linear(a, b), nn.ReLU(), nn.Dropout(spec.dropout)]
            layers.append(nn.Linear(dims[-1], spec.outputs))
            self.head = nn.Sequential(*layers)
        else:
            raise ValueError(f"unknown regressor kind {spec.kind!r}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map stacked MFCC contexts (B, context * n_mfcc) to rotation vectors (B, 3), and
        the activity as a 4th column when the spec has it."""
        if self.conv is None:
            return self.head(x)
        frames = x.reshape(x.shape[0], self.context, self.n_mfcc).transpose(1, 2)
        return self.head(self.conv(frames).flatten(1))


@torch.no_grad()
def predict_table(model: nn.Module, table: FrameTable, batch: int = 4096) -> np.ndarray:
    """Normalised predictions for every frame of a table, (len(table), outputs)."""
    model.eval()
    out = np.empty((len(table), table.targets.shape[1]), dtype=np.float32)
    for i in range(0, len(table), batch):
        idx = np.arange(i, min(i + batch, len(table)))
        out[idx] = model(torch.from_numpy(table.inputs(idx))).numpy()
    return out


def table_loss(model: nn.Module, table: FrameTable, inv_var: torch.Tensor) -> float:
    """Normalised MSE of the model over every frame of a table."""
    err = (predict_table(model, table) - table.targets) ** 2 * inv_var.numpy()
    return float(err.mean())


def train_regressor(spec: RegSpec, train: FrameTable, val: FrameTable, budget: Budget,
                    seed: int = 0, progress: bool = False) -> TrainResult:
    """Train with Adam on normalised MSE, early stopping on the validation table."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = FrameRegressor(spec, train.n_mfcc)
    opt = torch.optim.Adam(model.parameters(), lr=budget.lr)
    inv_var = torch.from_numpy(1.0 / np.maximum(train.targets.var(axis=0), 1e-8)).float()
    n_ex = min(budget.examples_per_epoch or len(train), len(train))
    result = TrainResult(model=model)
    best_state = copy.deepcopy(model.state_dict())
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget.max_epochs, desc=f"regressor {spec.label}", unit="epoch",
                   leave=False)
    bad = 0
    for epoch in range(1, budget.max_epochs + 1):
        model.train()
        order = rng.choice(len(train), size=n_ex, replace=False)
        running = 0.0
        for i in range(0, n_ex, budget.batch_size):
            idx = order[i:i + budget.batch_size]
            x, y = train.batch(idx)
            opt.zero_grad()
            loss = (((model(torch.from_numpy(x)) - torch.from_numpy(y)) ** 2) * inv_var).mean()
            loss.backward()
            opt.step()
            running += loss.item() * len(idx)
        val_loss = table_loss(model, val, inv_var)
        result.history.append({"epoch": epoch, "train_loss": running / n_ex, "val": val_loss})
        if val_loss < result.best_val - 1e-6:
            result.best_val, result.best_epoch, bad = val_loss, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val=f"{val_loss:.4f}", best=f"{result.best_val:.4f}")
        if bad >= budget.patience:
            result.stopped = f"early stop (no gain for {budget.patience} epochs)"
            break
        if time.perf_counter() - t0 > budget.max_seconds:
            result.stopped = f"time budget {budget.max_seconds:.0f} s"
            break
    else:
        result.stopped = f"max epochs {budget.max_epochs}"
    return finish_training(result, model, best_state, bar, t0, f"regressor {spec.label}")
