"""Post-processing vs a brute-force, float64 loop over every (query, class) pair."""

from __future__ import annotations

import math

import pytest
import torch

from odinseg.errors import InputError
from odinseg.model.postprocess import instances_from_logits, semantic_from_logits


def _reference_instances(class_logits, mask_logits, topk, ignore):
    """Plain python: every (q, c) scored, sorted by (-prob, q, c), first k kept."""
    logits = class_logits.double().tolist()
    masks = mask_logits.double().tolist()
    rows = []
    for q, row in enumerate(logits):
        denom = sum(math.exp(v) for v in row)
        for c in range(len(row) - 1):
            if c in ignore:
                continue
            rows.append((-math.exp(row[c]) / denom, q, c))
    rows.sort()
    out = []
    for neg_prob, q, c in rows[: (len(logits) if topk is None else topk)]:
        mask = [m > 0 for m in masks[q]]
        inside = [1 / (1 + math.exp(-m)) for m, keep in zip(masks[q], mask) if keep]
        mean = sum(inside) / len(inside) if inside else 0.0
        out.append((mask, c, -neg_prob * mean))
    return out


@pytest.mark.parametrize("topk,ignore", [(None, ()), (7, (0, 1)), (1000, (2,)), (0, ())])
def test_instances_match_brute_force(topk, ignore):
    gen = torch.Generator().manual_seed(0)
    class_logits = torch.randn(6, 5, generator=gen) * 3
    mask_logits = torch.randn(6, 40, generator=gen) * 2
    mask_logits[3] = -1.0  # an empty mask: score 0
    masks, classes, scores = instances_from_logits(class_logits, mask_logits, topk=topk,
                                                   ignore_classes=ignore)
    ref = _reference_instances(class_logits, mask_logits, topk, ignore)
    assert masks.dtype == torch.bool and classes.dtype == torch.int64
    assert masks.shape == (len(ref), 40) and classes.shape == scores.shape == (len(ref),)
    for k, (mask, c, score) in enumerate(ref):
        assert masks[k].tolist() == mask
        assert int(classes[k]) == c
        assert float(scores[k]) == pytest.approx(score, rel=1e-5, abs=1e-7)
    assert not set(classes.tolist()) & set(ignore)


def test_instances_ties_are_ordered_by_query_then_class():
    class_logits = torch.zeros(3, 4)  # every probability equal
    mask_logits = torch.ones(3, 2)
    _, classes, _ = instances_from_logits(class_logits, mask_logits, topk=5)
    assert classes.tolist() == [0, 1, 2, 0, 1]


def test_semantic_matches_brute_force():
    gen = torch.Generator().manual_seed(1)
    class_logits = torch.randn(5, 4, generator=gen)
    mask_logits = torch.randn(5, 30, generator=gen)
    probs = class_logits.double().softmax(-1)[:, :-1]
    sig = mask_logits.double().sigmoid()
    expected = []
    for t in range(30):
        sums = [sum(float(probs[q, c] * sig[q, t]) for q in range(5)) for c in range(3)]
        expected.append(max(range(3), key=lambda c: sums[c]))
    assert semantic_from_logits(class_logits, mask_logits).tolist() == expected
    ignored = semantic_from_logits(class_logits, mask_logits, ignore_classes=(expected[0],))
    assert expected[0] not in ignored.tolist()


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match="mask_logits"):
        instances_from_logits(torch.zeros(3, 4), torch.zeros(2, 5))
    with pytest.raises(InputError, match="class_logits"):
        instances_from_logits(torch.full((3, 4), float("nan")), torch.zeros(3, 5))
    with pytest.raises(InputError, match="ignore_classes"):
        instances_from_logits(torch.zeros(3, 4), torch.zeros(3, 5), ignore_classes=(3,))
    with pytest.raises(InputError, match="ignore_classes"):
        semantic_from_logits(torch.zeros(3, 3), torch.zeros(3, 5), ignore_classes=(0, 1))
    with pytest.raises(InputError, match="topk"):
        instances_from_logits(torch.zeros(3, 4), torch.zeros(3, 5), topk=-1)
