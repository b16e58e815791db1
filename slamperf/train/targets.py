"""Training targets per formulation, and model outputs read back as class distributions.

Classification trains on the table's classes directly. Regression regresses, per head,
z = (log1p(error) - mean) / std with train-split statistics (RPE is heavy-tailed, so its log
is closer to normal and no head dominates the MSE by its unit), and reads predictions as
classes with cut points recovered from the training split, so both formulations report the
same class metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from slamperf.train.config import Formulation
from slamperf.train.metrics import bin_values, inner_edges


@dataclass
class Targets:
    """Turns table rows into targets (B, 2) and outputs (B, 2, n) into distributions (B, 2, K)."""

    formulation: Formulation
    K: int
    mean: np.ndarray  # (2,), log1p-error mean per head (regression)
    std: np.ndarray  # (2,)
    edges: np.ndarray  # (2, K-1) raw-error class boundaries per head (regression)

    @classmethod
    def fit(cls, formulation: Formulation, K: int, train: pd.DataFrame) -> Targets:
        errors = train[["rpe_t", "rpe_r"]].to_numpy(np.float64)
        classes = train[["class_t", "class_r"]].to_numpy(np.int64)
        logs = np.log1p(errors)
        edges = np.stack([inner_edges(errors[:, h], classes[:, h], K) for h in range(2)])
        return cls(formulation, K, logs.mean(0), logs.std(0) + 1e-12, edges)

    def as_dict(self) -> dict[str, object]:
        """Plain form for checkpoints: what a predictor needs to read regression outputs."""
        return {
            "formulation": self.formulation.value,
            "log1p_mean": self.mean.tolist(),
            "log1p_std": self.std.tolist(),
            "edges": self.edges.tolist(),
        }

    def target(self, classes: torch.Tensor, errors: torch.Tensor) -> torch.Tensor:
        if self.formulation == Formulation.CLASSIFICATION:
            return classes
        z = (torch.log1p(errors.double()) - torch.from_numpy(self.mean)) / torch.from_numpy(
            self.std
        )
        return z.float()

    def probabilities(self, outputs: torch.Tensor) -> np.ndarray:
        """outputs (B, 2, n) -> (B, 2, K) predicted distributions."""
        if self.formulation == Formulation.CLASSIFICATION:
            return torch.softmax(outputs.float(), dim=2).cpu().numpy()
        z = outputs.float().squeeze(2).cpu().numpy().astype(np.float64)
        errors = np.expm1(z * self.std + self.mean)
        classes = np.stack([bin_values(errors[:, h], self.edges[h]) for h in range(2)], axis=1)
        return np.eye(self.K)[classes]
