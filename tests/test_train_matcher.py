"""Hungarian matching: costs vs float64 formulas, assignments vs brute force."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from odinseg.train.matcher import hungarian_match, hungarian_match_layers, match_cost


def reference_cost(class_logits, mask_logits, classes, masks, wc, wm, wd):
    """Loop-by-loop float64 cost of Mask2Former's matcher."""
    num_queries, num_points = mask_logits.shape
    cost = torch.zeros(num_queries, len(classes), dtype=torch.float64)
    for q in range(num_queries):
        logits = class_logits[q].tolist()
        top = max(logits)
        log_norm = top + math.log(sum(math.exp(v - top) for v in logits))
        for g, c in enumerate(classes.tolist()):
            prob = math.exp(logits[c] - log_norm)
            bce = 0.0
            inter = psum = tsum = 0.0
            for p in range(num_points):
                x, t = float(mask_logits[q, p]), float(masks[g, p])
                s = 1.0 / (1.0 + math.exp(-x))
                bce += -(t * math.log(s) + (1 - t) * math.log(1 - s))
                inter += s * t
                psum += s
                tsum += t
            dice = 1 - (2 * inter + 1) / (psum + tsum + 1)
            cost[q, g] = -wc * prob + wm * bce / num_points + wd * dice
    return cost


def brute_force(cost):
    """Minimum total cost over all one-to-one assignments of min(Q, G) pairs."""
    num_queries, num_targets = cost.shape
    best = math.inf
    if num_queries >= num_targets:
        for queries in itertools.permutations(range(num_queries), num_targets):
            best = min(best, sum(float(cost[q, g]) for g, q in enumerate(queries)))
    else:
        for targets in itertools.permutations(range(num_targets), num_queries):
            best = min(best, sum(float(cost[q, g]) for q, g in enumerate(targets)))
    return best


@pytest.mark.parametrize("num_queries, num_targets, seed", [
    (5, 3, 0), (4, 4, 1), (6, 2, 2), (3, 5, 3), (7, 4, 4), (1, 1, 5),
])
def test_match_cost_and_assignment_vs_brute_force(num_queries, num_targets, seed):
    g = torch.Generator().manual_seed(seed)
    num_classes, num_points = 4, 9
    class_logits = torch.randn(num_queries, num_classes + 1, generator=g, dtype=torch.float64) * 2
    mask_logits = torch.randn(num_queries, num_points, generator=g, dtype=torch.float64) * 3
    classes = torch.randint(0, num_classes, (num_targets,), generator=g)
    masks = (torch.rand(num_targets, num_points, generator=g) > 0.5).double()
    cost = match_cost(class_logits, mask_logits, classes, masks, weight_class=2.0, weight_mask=15.0,
                      weight_dice=6.0)
    expected = reference_cost(class_logits, mask_logits, classes, masks, 2.0, 15.0, 6.0)
    assert cost.dtype == torch.float64
    torch.testing.assert_close(cost, expected, rtol=1e-12, atol=1e-12)

    rows, cols = hungarian_match(cost)
    k = min(num_queries, num_targets)
    assert len(rows) == len(cols) == k
    assert len(set(rows.tolist())) == k and len(set(cols.tolist())) == k
    assert sum(float(cost[r, c]) for r, c in zip(rows, cols)) == pytest.approx(brute_force(cost), abs=1e-9)


def test_batched_layers_equal_per_layer():
    g = torch.Generator().manual_seed(7)
    class_logits = torch.randn(3, 6, 5, generator=g)
    mask_logits = torch.randn(3, 6, 20, generator=g)
    classes = torch.tensor([0, 3, 3])
    masks = (torch.rand(3, 3, 20, generator=g) > 0.4).float()
    batched = match_cost(class_logits, mask_logits, classes, masks, weight_class=2, weight_mask=5,
                         weight_dice=5)
    for layer, (rows, cols) in enumerate(hungarian_match_layers(batched)):
        single = match_cost(class_logits[layer], mask_logits[layer], classes, masks[layer],
                            weight_class=2, weight_mask=5, weight_dice=5)
        torch.testing.assert_close(batched[layer], single)
        single_rows, single_cols = hungarian_match(single)
        assert torch.equal(rows, single_rows) and torch.equal(cols, single_cols)


def test_empty_and_non_finite():
    rows, cols = hungarian_match(torch.zeros(5, 0))
    assert rows.numel() == 0 and cols.numel() == 0 and rows.dtype == torch.int64
    with pytest.raises(RuntimeError, match="not finite"):
        hungarian_match(torch.tensor([[0.0, float("nan")], [1.0, 2.0]]))


def test_perfect_prediction_is_matched_to_its_target():
    # query 2 predicts target 0 exactly and confidently, query 0 predicts target 1
    masks = torch.tensor([[1.0, 1, 0, 0], [0, 0, 1, 1]])
    mask_logits = torch.tensor([[-9.0, -9, 9, 9], [0.0, 0, 0, 0], [9.0, 9, -9, -9]])
    class_logits = torch.tensor([[0.0, 9, 0], [0, 0, 0], [9.0, 0, 0]])
    rows, cols = hungarian_match(match_cost(class_logits, mask_logits, torch.tensor([0, 1]), masks,
                                            weight_class=2, weight_mask=15, weight_dice=6))
    assert dict(zip(cols.tolist(), rows.tolist())) == {0: 2, 1: 0}
