"""The paper's architecture study (Lu & Shimodaira 2019, Tables 1 and 2), on our corpus.

Every configuration is trained the same way, within a fixed CPU budget: the paper's noise
(frame dropout at rate 0.5 and Gaussian N(0, 0.2), half of the examples each), Adam at
lr 1e-4, the same number of examples, early stopping on the validation speakers. Table 1:
150-300-60 and 150-3000-3000 with and without an input dropout layer (p = 0.2); Table 2:
150-3000-n for n = 60, 120, 180, 300, 3000, without it. Reported: normalised window MSE on
the training speakers and on the held-out test speakers, for each noise type.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from headsync.models.training.autoencoder import (
    AESpec,
    Budget,
    count_parameters,
    evaluate_sets,
    fixed_sets,
    train_autoencoder,
)
from headsync.models.training.data import Dataset, WindowTable, fit_norm

log = logging.getLogger(__name__)

PAPER_MIX = (("dropout", 0.5), ("gaussian", 0.5))
INPUT_DROPOUT = 0.2
TABLE1: list[tuple[tuple[int, ...], float]] = [
    ((150, 300, 60), 0.0), ((150, 300, 60), INPUT_DROPOUT),
    ((150, 3000, 3000), 0.0), ((150, 3000, 3000), INPUT_DROPOUT)]
TABLE2_MIDDLE = (60, 120, 180, 300, 3000)


@dataclass
class StudyBudget:
    """Per-configuration budget (the same for every row, so rows compare)."""

    max_epochs: int = 4
    examples_per_epoch: int = 12_000
    max_seconds: float = 150.0
    batch_size: int = 128
    eval_windows: int = 3000

    def budget(self) -> Budget:
        """The training :class:`Budget` for one study row (no early stopping)."""
        return Budget(max_epochs=self.max_epochs, max_seconds=self.max_seconds,
                      patience=self.max_epochs, batch_size=self.batch_size, lr=1e-4,
                      examples_per_epoch=self.examples_per_epoch)


def run_study(ds: Dataset, budget: StudyBudget | None = None, seed: int = 0,
              threads: int = 2, progress: bool = True) -> dict:
    """Train every configuration of Tables 1 and 2 and measure it. Returns JSON-able rows."""
    budget = budget or StudyBudget()
    torch.set_num_threads(threads)
    train, val, test = ds.split("train"), ds.split("val"), ds.split("test")
    norm = fit_norm([u.motion for u in train])
    drop_value = ((0.0 - norm.mean) / norm.std).astype(np.float32)
    t_train = WindowTable([u.motion for u in train], norm)
    t_val = WindowTable([u.motion for u in val], norm)
    t_test = WindowTable([u.motion for u in test], norm)
    kinds = ["dropout", "gaussian"]
    val_sets = fixed_sets(t_val, kinds, drop_value, 5, seed + 1, budget.eval_windows)
    train_sets = fixed_sets(t_train, kinds, drop_value, 5, seed + 2, budget.eval_windows)
    test_sets = fixed_sets(t_test, kinds, drop_value, 5, seed + 3, budget.eval_windows)
    inv_var = torch.from_numpy(1.0 / np.maximum(t_train.clean.var(axis=0), 1e-8)).float()

    configs: list[tuple[str, tuple[int, ...], float]] = []
    for enc, p in TABLE1:
        configs.append(("table1", enc, p))
    for n in TABLE2_MIDDLE:
        if n == 3000:
            continue  # 150-3000-3000 without input dropout is already a Table 1 row
        configs.append(("table2", (150, 3000, n), 0.0))
    rows = []
    cache: dict[tuple, dict] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(configs), desc="architecture study", unit="model")
    for i, (table, enc, p) in enumerate(configs):
        spec = AESpec(encoder=enc, residual=False, input_dropout=p, noise_mix=PAPER_MIX,
                      label=f"{'-'.join(map(str, enc))}{'+drop' if p else ''}")
        t0 = time.perf_counter()
        res = train_autoencoder(spec, t_train, val_sets, drop_value, budget.budget(),
                                seed=seed + 200 + i, progress=False)
        tr = evaluate_sets(res.model, train_sets, inv_var)
        te = evaluate_sets(res.model, test_sets, inv_var)
        row = {"table": table, "architecture": spec.architecture, "encoder": list(enc),
               "input_dropout": p, "params": count_parameters(res.model),
               "train_dropout": tr["dropout"], "train_gaussian": tr["gaussian"],
               "test_dropout": te["dropout"], "test_gaussian": te["gaussian"],
               "epochs": len(res.history), "best_epoch": res.best_epoch,
               "seconds": round(time.perf_counter() - t0, 1), "stopped": res.stopped}
        rows.append(row)
        cache[(enc, p)] = row
        if bar is not None:
            bar.update(1)
            bar.set_postfix(last=spec.label)
    if bar is not None:
        bar.close()
    # Table 2's n = 3000 row is the Table 1 model 150-3000-3000 without input dropout
    shared = dict(cache[((150, 3000, 3000), 0.0)])
    shared["table"] = "table2"
    rows.append(shared)
    return {"budget": asdict(budget), "seed": seed, "rows": rows,
            "noise": "dropout rate 0.5 per 50-frame window; Gaussian N(0, 0.2) normalised",
            "input_dropout_p": INPUT_DROPOUT}
