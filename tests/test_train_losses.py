"""Losses against hand-computed values: CE, squared EMD, MSE, and their head-weighted sum."""

from __future__ import annotations

import math

import pytest
import torch

from slamperf.train.config import LossKind
from slamperf.train.losses import cross_entropy, emd2, mse, total_loss

P = torch.tensor([0.1, 0.2, 0.4, 0.2, 0.1], dtype=torch.float64)


def test_emd2_and_ce_match_hand_computed_five_class_values() -> None:
    logits = torch.log(P).repeat(2, 1)  # softmax(log p) = p
    target = torch.tensor([2, 0])
    # CDF(p) = .1 .3 .7 .9 1; target 2: CDF(t) = 0 0 1 1 1 -> .01+.09+.09+.01 = .20
    # target 0: CDF(t) = 1 1 1 1 1 -> .81+.49+.09+.01 = 1.40; batch mean .80
    assert float(emd2(logits[:1], target[:1])) == pytest.approx(0.20, abs=1e-12)
    assert float(emd2(logits[1:], target[1:])) == pytest.approx(1.40, abs=1e-12)
    assert float(emd2(logits, target)) == pytest.approx(0.80, abs=1e-12)
    expected_ce = (-math.log(0.4) - math.log(0.1)) / 2
    assert float(cross_entropy(logits, target)) == pytest.approx(expected_ce, abs=1e-12)


def test_perfect_one_hot_prediction_costs_nothing() -> None:
    target = torch.tensor([0, 3, 4])
    logits = torch.full((3, 5), -60.0, dtype=torch.float64)
    logits[torch.arange(3), target] = 60.0
    assert float(emd2(logits, target)) == pytest.approx(0.0, abs=1e-20)
    assert float(cross_entropy(logits, target)) == pytest.approx(0.0, abs=1e-20)


def test_emd2_grows_with_class_distance_while_ce_does_not() -> None:
    target = torch.tensor([0])
    emds, ces = [], []
    for j in range(1, 5):
        probs = torch.full((1, 5), 0.025, dtype=torch.float64)
        probs[0, j] = 0.9
        emds.append(float(emd2(torch.log(probs), target)))
        ces.append(float(cross_entropy(torch.log(probs), target)))
    assert all(a < b for a, b in zip(emds, emds[1:], strict=False))
    assert max(ces) - min(ces) < 1e-12  # CE sees only the probability of the true class
    # mass 0.9 at distance j: CDF gap 0.9+ over j bins -> roughly linear growth in j
    assert emds[3] > 3 * emds[0]


def test_gradients_flow_through_every_loss() -> None:
    logits = torch.zeros(4, 5, requires_grad=True)
    target = torch.tensor([0, 1, 3, 4])
    for loss_fn in (emd2, cross_entropy):
        logits.grad = None
        loss_fn(logits, target).backward()
        assert logits.grad is not None and logits.grad.abs().sum() > 0
        # descending the gradient puts more mass on the true class
        assert logits.grad[torch.arange(4), target].lt(0).all()
    pred = torch.zeros(4, 1, requires_grad=True)
    mse(pred, torch.tensor([1.0, 2.0, 0.0, -1.0])).backward()
    assert torch.allclose(pred.grad.squeeze(1), torch.tensor([-0.5, -1.0, 0.0, 0.5]))


def test_total_loss_is_the_weighted_sum_of_the_heads() -> None:
    logits = torch.log(P).view(1, 1, 5).repeat(1, 2, 1)  # (B=1, heads=2, K=5)
    targets = torch.tensor([[2, 0]])
    total, (loss_t, loss_r) = total_loss(LossKind.EMD2, logits, targets, (2.0, 0.5))
    assert float(loss_t) == pytest.approx(0.20, abs=1e-12)
    assert float(loss_r) == pytest.approx(1.40, abs=1e-12)
    assert float(total) == pytest.approx(2.0 * 0.20 + 0.5 * 1.40, abs=1e-12)
    pred = torch.tensor([[[1.0], [0.0]], [[3.0], [2.0]]])  # (B=2, 2, 1)
    total, (mse_t, mse_r) = total_loss(
        LossKind.MSE, pred, torch.tensor([[0.0, 0.0], [1.0, 0.0]]), (1.0, 1.0)
    )
    assert float(mse_t) == pytest.approx((1 + 4) / 2)
    assert float(mse_r) == pytest.approx((0 + 4) / 2)
    assert float(total) == pytest.approx(4.5)
