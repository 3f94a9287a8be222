"""Set criterion: losses vs float64 reference formulas, GT token masks, sampling, empty GT."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import pytest
import torch

from odinseg.train.criterion import LossConfig, SetCriterion, Targets, token_masks
from odinseg.train.sampling import importance_sample_coords, point_sample, random_token_subset

F64 = torch.float64


def sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def ref_bce(logits, targets):
    return sum(-(t * math.log(sigmoid(x)) + (1 - t) * math.log(1 - sigmoid(x)))
               for x, t in zip(logits, targets)) / len(logits)


def ref_dice(logits, targets):
    probs = [sigmoid(x) for x in logits]
    inter = sum(p * t for p, t in zip(probs, targets))
    return 1 - (2 * inter + 1) / (sum(probs) + sum(targets) + 1)


def ref_log_softmax(row):
    top = max(row)
    norm = top + math.log(sum(math.exp(v - top) for v in row))
    return [v - norm for v in row]


def ref_token_masks(point_instance, point_to_token, num_tokens, num_instances):
    masks = [[0.0] * num_tokens for _ in range(num_instances)]
    for t in range(num_tokens):
        members = [int(i) for i, tok in zip(point_instance, point_to_token) if int(tok) == t]
        for g in range(num_instances):
            if members and members.count(g) > len(members) / 2:
                masks[g][t] = 1.0
    return masks


def ref_criterion_3d(class_logits, mask_logits, gts, cfg, num_classes):
    """Brute-force matching (permutations) + loss formulas, float64, deep supervision."""
    num_layers, batch, num_queries, _ = class_logits.shape
    total = 0.0
    num_masks = sum(len(classes) for classes, _ in gts)
    per_layer = []
    for layer in range(num_layers):
        ce_sum = weight_sum = bce_sum = dice_sum = 0.0
        for b in range(batch):
            classes, masks = gts[b]
            logits = mask_logits[b][layer].tolist()
            probs = [[math.exp(v) for v in ref_log_softmax(row)] for row in class_logits[layer, b].tolist()]

            cost = [[-cfg.class_weight * probs[q][classes[g]] + cfg.mask_weight * ref_bce(logits[q], masks[g])
                     + cfg.dice_weight * ref_dice(logits[q], masks[g]) for g in range(len(classes))]
                    for q in range(num_queries)]
            best, assignment = math.inf, {}
            for queries in itertools.permutations(range(num_queries), len(classes)):
                value = sum(cost[q][g] for g, q in enumerate(queries))
                if value < best:
                    best, assignment = value, {q: g for g, q in enumerate(queries)}
            for q in range(num_queries):
                target = classes[assignment[q]] if q in assignment else num_classes
                weight = 1.0 if q in assignment else cfg.no_object_weight
                ce_sum += -weight * ref_log_softmax(class_logits[layer, b, q].tolist())[target]
                weight_sum += weight
            for q, g in assignment.items():
                bce_sum += ref_bce(logits[q], masks[g])
                dice_sum += ref_dice(logits[q], masks[g])
        norm = max(num_masks, 1)
        value = (cfg.class_weight * ce_sum / weight_sum + cfg.mask_weight * bce_sum / norm
                 + cfg.dice_weight * dice_sum / norm)
        per_layer.append((ce_sum / weight_sum, bce_sum / norm, dice_sum / norm))
        total += value
    return total, per_layer


def make_3d_case(seed, num_layers=3, num_queries=5, num_classes=4, instances=(3, 0, 2)):
    g = torch.Generator().manual_seed(seed)
    batch = len(instances)
    class_logits = torch.randn(num_layers, batch, num_queries, num_classes + 1, generator=g, dtype=F64)
    mask_logits, point_to_token, targets = [], [], []
    for num_instances in instances:
        num_tokens, num_points = 7, 30
        tokens = torch.cat([torch.arange(num_tokens), torch.randint(0, num_tokens, (num_points - num_tokens,),
                                                                    generator=g)])
        point_instance = torch.randint(-1, max(num_instances, 1), (num_points,), generator=g)
        if num_instances == 0:
            point_instance[:] = -1
        classes = torch.randint(0, num_classes, (num_instances,), generator=g)
        mask_logits.append(torch.randn(num_layers, num_queries, num_tokens, generator=g, dtype=F64) * 2)
        point_to_token.append(tokens)
        targets.append(Targets(classes=classes, point_instance=point_instance))
    output = SimpleNamespace(class_logits=class_logits, mask_logits=mask_logits, point_to_token=point_to_token)
    return output, targets


def test_token_masks_vs_brute_force():
    g = torch.Generator().manual_seed(0)
    point_to_token = torch.randint(0, 9, (80,), generator=g)
    point_instance = torch.randint(-1, 4, (80,), generator=g)
    masks = token_masks(point_instance, point_to_token, 10, 4)  # token 9 may be empty
    assert masks.tolist() == ref_token_masks(point_instance, point_to_token, 10, 4)
    # exactly half is not a majority
    half = token_masks(torch.tensor([0, 1]), torch.tensor([0, 0]), 1, 2)
    assert half.tolist() == [[0.0], [0.0]]


def test_token_masks_through_voxels_vs_brute_force():
    g = torch.Generator().manual_seed(1)
    point_to_voxel = torch.randint(0, 20, (120,), generator=g)
    voxel_to_token = torch.randint(0, 6, (20,), generator=g)
    point_instance = torch.randint(-1, 3, (120,), generator=g)
    masks = token_masks(point_instance, voxel_to_token[point_to_voxel], 6, 3,
                        point_to_voxel=point_to_voxel, voxel_to_token=voxel_to_token)
    voxel_instance = []
    for v in range(20):
        members = [int(i) for i, vox in zip(point_instance, point_to_voxel) if int(vox) == v]
        winners = [k for k in range(3) if members and members.count(k) > len(members) / 2]
        voxel_instance.append(winners[0] if winners else -1)
    expected = ref_token_masks(torch.tensor(voxel_instance), voxel_to_token, 6, 3)
    assert masks.tolist() == expected


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_3d_losses_match_float64_reference(seed):
    cfg = LossConfig()
    output, targets = make_3d_case(seed)
    out = SetCriterion(cfg, num_classes=4)(output, targets, sample_seeds=[1, 2, 3])
    gts = []
    for target, tokens, logits in zip(targets, output.point_to_token, output.mask_logits):
        masks = ref_token_masks(target.point_instance, tokens, logits.shape[-1], len(target.classes))
        keep = [g for g, m in enumerate(masks) if any(m)]  # instances owning no token are dropped
        gts.append(([int(target.classes[g]) for g in keep], [masks[g] for g in keep]))
    expected, per_layer = ref_criterion_3d(output.class_logits, output.mask_logits, gts, cfg, 4)
    assert out.loss.dtype == F64
    assert float(out.loss) == pytest.approx(expected, rel=1e-10)
    assert out.terms["loss_ce"] == pytest.approx(per_layer[-1][0], rel=1e-10)
    assert out.terms["loss_dice"] == pytest.approx(per_layer[-1][2], rel=1e-10)
    assert out.terms["num_masks"] == sum(len(c) for c, _ in gts)


def test_deep_supervision_off_uses_last_layer_only():
    cfg = LossConfig(deep_supervision=False)
    output, targets = make_3d_case(5)
    loss = SetCriterion(cfg, 4)(output, targets, [0, 0, 0]).loss
    last = SimpleNamespace(class_logits=output.class_logits[-1:], mask_logits=[m[-1:] for m in output.mask_logits],
                           point_to_token=output.point_to_token)
    assert float(loss) == pytest.approx(float(SetCriterion(LossConfig(), 4)(last, targets, [0, 0, 0]).loss),
                                        rel=1e-12)


def test_empty_ground_truth_everywhere():
    output, targets = make_3d_case(3, instances=(0, 0))
    for m in output.mask_logits:
        m.requires_grad_(True)
    output.class_logits.requires_grad_(True)
    out = SetCriterion(LossConfig(), 4)(output, targets, [0, 1])
    # every query is no-object: loss = class_weight * sum over layers of the mean no-object NLL
    log_probs = output.class_logits.detach().log_softmax(-1)[..., -1]
    expected = LossConfig().class_weight * float(-log_probs.mean(dim=(1, 2)).sum())
    assert float(out.loss.detach()) == pytest.approx(expected, rel=1e-10)
    out.loss.backward()
    assert all(m.grad is not None and float(m.grad.abs().max()) == 0.0 for m in output.mask_logits)
    assert out.terms["num_masks"] == 0


def test_3d_token_subsets_bound_the_loss_support():
    cfg = LossConfig(max_tokens=3, deep_supervision=False)
    output, _ = make_3d_case(4, num_layers=1, instances=(2,))
    output.point_to_token = [torch.arange(7)]
    targets = [Targets(classes=torch.tensor([1, 2]), point_instance=torch.tensor([0, 0, 0, 1, 1, -1, 1]))]
    output.mask_logits[0].requires_grad_(True)
    SetCriterion(cfg, 4)(output, targets, [9]).loss.backward()
    used_tokens = (output.mask_logits[0].grad[0].abs().sum(0) > 0).sum()
    assert 0 < int(used_tokens) <= 3
    # same seed -> same subsets
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(random_token_subset(100, 10, g1), random_token_subset(100, 10, g2))
    assert random_token_subset(10, 10, g1) is None


def test_point_sample_is_bilinear_with_edge_clamping():
    g = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 3, 5, 7, generator=g, dtype=F64)
    coords = torch.rand(2, 11, 2, generator=g, dtype=F64)
    values = point_sample(maps, coords)
    height, width = 5, 7
    for n in range(2):
        for p in range(11):
            # pixel centres at (i + 0.5) / size; outside the centres the edge value holds
            x = min(max(float(coords[n, p, 0]) * width - 0.5, 0.0), width - 1.0)
            y = min(max(float(coords[n, p, 1]) * height - 0.5, 0.0), height - 1.0)
            x0, y0 = min(int(math.floor(x)), width - 2), min(int(math.floor(y)), height - 2)
            fx, fy = x - x0, y - y0
            for c in range(3):
                m = maps[n, c]
                expected = ((1 - fx) * (1 - fy) * m[y0, x0] + fx * (1 - fy) * m[y0, x0 + 1]
                            + (1 - fx) * fy * m[y0 + 1, x0] + fx * fy * m[y0 + 1, x0 + 1])
                assert float(values[n, c, p]) == pytest.approx(float(expected), abs=1e-12)


def test_importance_sampling_picks_the_most_uncertain_candidates():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 8, 8, generator=g) * 4
    coords = importance_sample_coords(logits, 40, 3.0, 0.75, torch.Generator().manual_seed(1))
    assert coords.shape == (3, 40, 2) and float(coords.min()) >= 0 and float(coords.max()) < 1
    # the candidates are the generator's first 3 * 40 uniform points per mask
    candidates = torch.rand(3, 120, 2, generator=torch.Generator().manual_seed(1))
    uncertainty = point_sample(logits[:, None], candidates)[:, 0].abs()
    for n in range(3):
        threshold = uncertainty[n].sort().values[29]
        chosen = point_sample(logits[n:n + 1, None], coords[n:n + 1, :30])[0, 0].abs()
        assert float(chosen.max()) <= float(threshold) + 1e-6


def test_2d_losses_match_reference_on_constant_maps():
    """Constant logit maps and full masks make every sampled point equivalent, so the
    point-sampled 2D losses have a closed form (float64 brute force below)."""
    cfg = LossConfig(num_points=64)
    num_layers, num_queries, num_classes, num_points = 2, 4, 3, 64
    g = torch.Generator().manual_seed(0)
    class_logits = torch.randn(num_layers, 2, num_queries, num_classes + 1, generator=g, dtype=F64)
    constants = torch.randn(num_layers, 2, num_queries, generator=g, dtype=F64) * 2
    mask_logits = constants[..., None, None].expand(-1, -1, -1, 4, 6).clone()  # stride 4 of 16 x 24
    classes = [2, 0]
    targets = [Targets(classes=torch.tensor(classes), masks=torch.ones(2, 16, 24, dtype=torch.bool)),
               Targets(classes=torch.zeros(0, dtype=torch.int64), masks=torch.zeros(0, 16, 24, dtype=torch.bool))]
    output = SimpleNamespace(class_logits=class_logits, mask_logits=mask_logits)
    out = SetCriterion(cfg, num_classes)(output, targets, [3, 4])

    expected = 0.0
    for layer in range(num_layers):
        probs = [sigmoid(float(constants[layer, 0, q])) for q in range(num_queries)]
        mask_terms = [(-math.log(p), 1 - (2 * num_points * p + 1) / (num_points * p + num_points + 1))
                      for p in probs]
        cost = [[-cfg.class_weight * math.exp(ref_log_softmax(class_logits[layer, 0, q].tolist())[classes[g]])
                 + cfg.mask_weight * mask_terms[q][0] + cfg.dice_weight * mask_terms[q][1] for g in range(2)]
                for q in range(num_queries)]
        totals = {qs: sum(cost[q][g] for g, q in enumerate(qs))
                  for qs in itertools.permutations(range(num_queries), 2)}
        best = min(totals, key=totals.get)
        ce_sum = weight_sum = bce_sum = dice_sum = 0.0
        for b in range(2):
            for q in range(num_queries):
                matched = b == 0 and q in best
                target = classes[best.index(q)] if matched else num_classes
                weight = 1.0 if matched else cfg.no_object_weight
                ce_sum -= weight * ref_log_softmax(class_logits[layer, b, q].tolist())[target]
                weight_sum += weight
        for q in best:
            bce, dice = mask_terms[q]
            bce_sum += bce
            dice_sum += dice
        expected += (cfg.class_weight * ce_sum / weight_sum + cfg.mask_weight * bce_sum / 2
                     + cfg.dice_weight * dice_sum / 2)
    assert float(out.loss) == pytest.approx(expected, rel=1e-10)


def test_2d_gradients_reach_matched_masks():
    cfg = LossConfig(num_points=200)
    g = torch.Generator().manual_seed(1)
    class_logits = torch.randn(1, 1, 3, 3, generator=g, requires_grad=True)
    mask_logits = torch.randn(1, 1, 3, 8, 8, generator=g, requires_grad=True)
    masks = torch.zeros(1, 32, 32, dtype=torch.bool)
    masks[0, :16] = True
    out = SetCriterion(cfg, 2)(SimpleNamespace(class_logits=class_logits, mask_logits=mask_logits),
                               [Targets(classes=torch.tensor([1]), masks=masks[:, :30, :31])], [0])
    out.loss.backward()
    per_query = mask_logits.grad.abs().flatten(3).sum(-1)[0, 0]
    assert int((per_query > 0).sum()) == 1  # only the matched query's mask gets a gradient
    assert torch.isfinite(class_logits.grad).all() and float(class_logits.grad.abs().sum()) > 0


def test_bad_targets_give_clear_errors():
    output, targets = make_3d_case(0, instances=(2,))
    with pytest.raises(ValueError, match=r"target classes: expected model class indices in \[0, 4\)"):
        SetCriterion(LossConfig(), 4)(output, [Targets(torch.tensor([7, 0]), point_instance=targets[0].point_instance)],
                                      [0])
    with pytest.raises(ValueError, match="expected 6 classes"):
        SetCriterion(LossConfig(), 5)(output, targets, [0])
    with pytest.raises(ValueError, match="one per sample"):
        SetCriterion(LossConfig(), 4)(output, targets, [0, 1])


def test_real_odin_outputs_train_in_2d_and_3d():
    """The criterion on ODIN's own outputs (2D ImageBatch and 3D SceneBatch): finite loss,
    gradients reach the mask head and the class head."""
    from _train_fixtures import make_floor_scene

    from odinseg.config import apply_overrides
    from odinseg.data.classes import scannet20
    from odinseg.model.batch import ImageBatch, SceneBatch
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny
    from odinseg.train.data import instance_targets_2d, instance_targets_3d

    torch.manual_seed(0)
    classes = scannet20()
    model = ODIN(apply_overrides(odin_tiny(len(classes)), ["decoder.num_queries=8", "decoder.layers=2",
                                                           "pixel_decoder.num_layers=1"]))
    criterion = SetCriterion(LossConfig(num_points=200), len(classes))
    scene = make_floor_scene(hw=(24, 32)).select_views([0, 3])
    losses = {}
    for mode in ("2d", "3d"):
        model.zero_grad()
        if mode == "2d":
            inputs = ImageBatch(scene.rgb)
            targets = [instance_targets_2d(scene.instance[v], scene.semantic[v], classes) for v in range(2)]
        else:
            inputs = SceneBatch.from_scenes([scene])
            targets = [instance_targets_3d(scene, classes)]
        out = criterion(model(inputs), targets, list(range(len(targets))))
        out.loss.backward()
        grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
        assert torch.isfinite(out.loss) and out.terms["num_masks"] > 0
        assert all(torch.isfinite(g).all() for g in grads.values())
        assert any("mask_decoder" in n and float(g.abs().sum()) > 0 for n, g in grads.items())
        losses[mode] = out.terms
    assert losses["3d"]["loss_mask"] > 0 and losses["2d"]["loss_mask"] > 0
