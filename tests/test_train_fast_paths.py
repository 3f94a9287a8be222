"""Training's fast paths against their references: the weighted gather of the IDW transfer,
kNN without the exactness pass (fast_knn, KD-trees reused), the gathered kNN attention, the
channels-last stride-4 row convs, the matcher's pairwise BCE, the unsorted top-k of importance
sampling, and whole 3D and 2D training steps (loss and every gradient)."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from odinseg.geometry import choose_backend, fast_knn, interpolate_idw, knn
from odinseg.geometry.interpolate import (
    WEIGHTED_GATHER,
    weighted_gather,
    weighted_gather_reference,
)
from odinseg.geometry.knn import numba_available
from odinseg.model.batch import ImageBatch, SceneBatch
from odinseg.model.fusion import KNN_ATTENTION, knn_attention_reference
from odinseg.model.odin import ODIN, _row_image
from odinseg.model.pixel_decoder import PixelDecoder, PixelDecoderConfig
from odinseg.model.presets import odin_tiny
from odinseg.train.criterion import LossConfig, SetCriterion, Targets
from odinseg.train.matcher import (
    PAIRWISE_BCE,
    pairwise_sigmoid_bce,
    pairwise_sigmoid_bce_reference,
)
from odinseg.train.optim import (
    ADAMW_IMPLEMENTATIONS,
    OptimConfig,
    build_optimizer,
    load_optimizer_state,
    set_learning_rate,
)
from odinseg.train.sampling import importance_sample_coords, point_sample, uniform_coords


def test_weighted_gather_matches_reference_with_gradients():
    """The embedding_bag forward / transposed backward equals k index_selects (float64),
    with zero-weight (missing) neighbours and source rows nobody reads."""
    gen = torch.Generator().manual_seed(0)
    num_src, num_dst, channels, k = 300, 5000, 7, 8
    rows = torch.randint(0, num_src - 20, (num_dst, k), generator=gen)  # last 20 rows unread
    weights = torch.rand(num_dst, k, generator=gen)
    weights[::5, -3:] = 0.0
    src = torch.randn(num_src, channels, generator=gen, dtype=torch.float64, requires_grad=True)
    grad = torch.randn(num_dst, channels, generator=gen)
    results = []
    for impl in ("reference", "fast"):
        src.grad = None
        out = weighted_gather(src, rows, weights, impl=impl)
        out.backward(grad)
        results.append((out.detach(), src.grad.clone()))
    (ref_out, ref_grad), (out, src_grad) = results
    torch.testing.assert_close(out, ref_out, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(src_grad, ref_grad, rtol=1e-12, atol=1e-12)
    assert torch.equal(src_grad[-20:], torch.zeros(20, channels, dtype=torch.float64))
    assert set(WEIGHTED_GATHER) == {"fast", "reference"}
    empty = weighted_gather(src, rows[:0], weights[:0])
    assert empty.shape == (0, channels)


def test_interpolate_idw_fast_and_reference_agree_with_empty_scene():
    gen = torch.Generator().manual_seed(1)
    src = torch.rand(120, 3, generator=gen)
    dst = torch.rand(90, 3, generator=gen)
    feats = torch.randn(120, 5, generator=gen, requires_grad=True)
    src_offsets, dst_offsets = torch.tensor([0, 70, 70, 120]), torch.tensor([0, 30, 60, 90])
    outs = []
    for impl in ("reference", "fast"):
        feats.grad = None
        out = interpolate_idw(src, feats, dst, 8, src_offsets=src_offsets, dst_offsets=dst_offsets,
                              impl=impl)
        out.square().sum().backward()
        outs.append((out.detach(), feats.grad.clone()))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(outs[1][1], outs[0][1], rtol=1e-6, atol=1e-6)
    assert torch.equal(outs[1][0][30:60], torch.zeros(30, 5))  # scene 1 has no sources


def test_fast_knn_matches_exact_knn_without_ties():
    """Random float64 clouds have no tied keys: the fast path gives the exact neighbours and
    distances, per scene, with k larger than a scene and an empty scene."""
    gen = torch.Generator().manual_seed(2)
    reference = torch.rand(400, 3, generator=gen) * 3
    query = torch.rand(250, 3, generator=gen) * 3
    ro, qo = torch.tensor([0, 5, 5, 400]), torch.tensor([0, 50, 100, 250])
    exact = knn(query, reference, 8, query_offsets=qo, reference_offsets=ro)
    fast = knn(query, reference, 8, query_offsets=qo, reference_offsets=ro, backend="kdtree_fast")
    assert torch.equal(fast[1], exact[1])
    torch.testing.assert_close(fast[0], exact[0], rtol=1e-15, atol=0)
    assert torch.equal(fast[1][:50, 5:], torch.full((50, 3), -1))  # scene 0 has 5 points
    assert torch.equal(fast[1][50:100], torch.full((50, 8), -1))  # scene 1 has none
    with fast_knn():
        auto = knn(query.float(), reference.float(), 8, query_offsets=qo, reference_offsets=ro)
    assert torch.equal(auto[1], exact[1]) and auto[0].dtype == torch.float32


def test_fast_knn_choice_and_tree_reuse():
    exact_default = "numba" if numba_available() else "grid"
    assert choose_backend(torch.device("cpu")) == exact_default
    gen = torch.Generator().manual_seed(3)
    reference = torch.rand(200, 3, generator=gen)
    query = torch.rand(40, 3, generator=gen)
    with fast_knn():
        assert choose_backend(torch.device("cpu")) == "kdtree_fast"
        assert choose_backend(torch.device("cuda")) == "chunked"
        first = knn(query, reference, 4)
        again = knn(query[:10], reference, 4)  # the tree of `reference` is reused
        assert torch.equal(again[1], first[1][:10])
        reference.mul_(-1.0)  # changed in place: the cached tree must not be used
        moved = knn(query, reference, 4)
        assert torch.equal(moved[1], knn(query, reference, 4, backend="kdtree")[1])
        with fast_knn(False):
            assert choose_backend(torch.device("cpu")) == exact_default
    assert choose_backend(torch.device("cpu")) == exact_default


def test_row_image_convolutions_match_the_column_layout():
    """The stride-4 target level through forward_output as a channels-last row view equals
    the [1,C,T,1] column layout it replaces (outputs and gradients)."""
    torch.manual_seed(4)
    decoder = PixelDecoder(PixelDecoderConfig(dim=32, mask_dim=16, num_layers=1, ffn_dim=64,
                                              norm_groups=8), {"res2": 8, "res3": 16, "res4": 24,
                                                                "res5": 32})
    skip, upsampled = torch.randn(500, 8), torch.randn(500, 32)
    results = []
    for layout in ("column", "row"):
        s, u = skip.clone().requires_grad_(), upsampled.clone().requires_grad_()
        if layout == "column":
            out = decoder.forward_output(s.T[None, :, :, None], u.T[None, :, :, None])[0, :, :, 0].T
        else:
            out = decoder.forward_output(_row_image(s), _row_image(u))[0, :, 0, :].T
        out.backward(torch.linspace(-1, 1, out.numel()).view_as(out))
        results.append((out.detach(), s.grad, u.grad))
    for fast, ref in zip(results[1], results[0]):
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)


def test_pairwise_bce_fast_matches_reference():
    """One softplus and one product equal the two-softplus formulation (float64) at the
    recipe's matching size (7 layers x 50 queries x 3136 points), with saturated logits
    (+-40, where a cancellation would show), soft (bilinear) and hard targets, no target."""
    gen = torch.Generator().manual_seed(6)
    logits = torch.randn(7, 50, 3136, generator=gen, dtype=torch.float64) * 4
    logits[:, :5] = torch.where(logits[:, :5] > 0, 40.0, -40.0)
    targets = torch.rand(7, 6, 3136, generator=gen, dtype=torch.float64)
    targets[:, :3] = targets[:, :3].round()
    fast = pairwise_sigmoid_bce(logits, targets)
    reference = pairwise_sigmoid_bce(logits, targets, impl="reference")
    assert fast.shape == (7, 50, 6)
    torch.testing.assert_close(fast, reference, rtol=1e-12, atol=1e-12)
    assert pairwise_sigmoid_bce(logits, targets[:, :0]).shape == (7, 50, 0)
    assert set(PAIRWISE_BCE) == {"fast", "reference"}


def test_importance_sampling_takes_the_sorted_top_k_set_with_ties():
    """The unsorted smallest-|logit| top-k picks the very candidates of the sorted top-k of
    -|logit| (what the code computed before), ties included: 35 masks of 32x32 logits that are
    piecewise constant in {-1, 0, 1} (so many candidates share the k-th value exactly), 9408
    candidates, 2352 uncertain points (the recipe's sizes)."""
    blocks = torch.randint(-1, 2, (35, 8, 8), generator=torch.Generator().manual_seed(7))
    logits = blocks.repeat_interleave(4, 1).repeat_interleave(4, 2).double()
    coords = importance_sample_coords(logits, 3136, 3.0, 0.75, torch.Generator().manual_seed(8))
    gen = torch.Generator().manual_seed(8)
    candidates = uniform_coords((35, 9408), gen)
    values = point_sample(logits[:, None], candidates)[:, 0].abs()
    index = torch.topk(-values, k=2352, dim=1).indices
    kth = values.gather(1, index).max(1, keepdim=True).values
    tied = (values == kth).sum(1) > (values.gather(1, index) == kth).sum(1)  # k-th value shared
    assert int(tied.sum()) >= 10  # with candidates left out
    expected = torch.gather(candidates, 1, index[..., None].expand(-1, -1, 2))
    for n in range(35):  # the same set of candidates, in some order
        assert sorted(map(tuple, coords[n, :2352].tolist())) == sorted(map(tuple, expected[n].tolist()))
    assert torch.equal(coords[:, 2352:], uniform_coords((35, 784), gen))


def _tiny_model() -> ODIN:
    config = odin_tiny(num_classes=5, dim=32)
    config.pixel_decoder.num_layers = 1
    config.pixel_decoder.ffn_dim = 64
    config.fusion.ffn_dim = 64
    config.decoder = dataclasses.replace(config.decoder, num_queries=6, layers=3, ffn_dim=64)
    torch.manual_seed(0)
    return ODIN(config).train()


def _scene_batch() -> tuple[SceneBatch, list[Targets]]:
    """Two scenes of cameras over a bumpy (random, tie-free) surface, with target points."""
    gen = torch.Generator().manual_seed(5)
    views, height, width = 3, 32, 48
    rgb = torch.randint(0, 256, (2 * views, 3, height, width), dtype=torch.uint8, generator=gen)
    depth = 1.5 + 0.3 * torch.rand(2 * views, height, width, generator=gen)
    K = torch.tensor([[40.0, 0, (width - 1) / 2], [0, 40.0, (height - 1) / 2], [0, 0, 1]]).expand(2 * views, 3, 3).clone()
    pose = torch.eye(4).repeat(2 * views, 1, 1)
    pose[:, 0, 3] = torch.arange(2 * views) % views * 0.125
    counts = (150, 200)
    points = torch.cat([torch.stack([torch.rand(n, generator=gen) * 0.5 - 0.25,
                                     torch.rand(n, generator=gen) * 0.4 - 0.2,
                                     1.5 + 0.3 * torch.rand(n, generator=gen)], 1)
                        for n in counts])
    batch = SceneBatch(rgb=rgb, depth=depth, intrinsics=K, cam_to_world=pose,
                       view_offsets=torch.tensor([0, views, 2 * views]), points=points,
                       point_offsets=torch.tensor([0, *counts]).cumsum(0),
                       segments=torch.randint(0, 15, (sum(counts),), generator=gen))
    targets = [Targets(classes=torch.tensor([1, 3]),
                       point_instance=torch.randint(-1, 2, (n,), generator=gen)) for n in counts]
    return batch, targets


def _step(fast: bool, dtype: torch.dtype = torch.float32) -> tuple[float, dict[str, torch.Tensor]]:
    model = _tiny_model().to(dtype)
    batch, targets = _scene_batch()
    criterion = SetCriterion(LossConfig(max_tokens=1000), 5)
    torch.manual_seed(1)  # the decoder's token sampling
    with fast_knn(fast):
        loss = criterion(model(batch), targets, [11, 12]).loss
    loss.backward()
    return float(loss.detach()), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _image_batch() -> tuple[ImageBatch, list[Targets]]:
    """Four 64x96 images with two to four random-rectangle instances each (one image none)."""
    gen = torch.Generator().manual_seed(9)
    rgb = torch.randint(0, 256, (4, 3, 64, 96), dtype=torch.uint8, generator=gen)
    targets = []
    for count in (3, 2, 0, 4):
        masks = torch.zeros(count, 64, 96, dtype=torch.bool)
        for g in range(count):
            top, left = (int(v) for v in torch.randint(0, 40, (2,), generator=gen))
            masks[g, top:top + 20 + 4 * g, left:left + 30] = True
        targets.append(Targets(classes=torch.randint(0, 5, (count,), generator=gen), masks=masks))
    return ImageBatch(rgb), targets


def _step_2d(dtype: torch.dtype = torch.float64) -> tuple[float, dict[str, torch.Tensor]]:
    model = _tiny_model().to(dtype)
    batch, targets = _image_batch()
    criterion = SetCriterion(LossConfig(num_points=500), 5)
    torch.manual_seed(1)
    loss = criterion(model(batch), targets, [21, 22, 23, 24]).loss
    loss.backward()
    return float(loss.detach()), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _use_references(monkeypatch) -> None:
    monkeypatch.setitem(WEIGHTED_GATHER, "fast", weighted_gather_reference)
    monkeypatch.setitem(KNN_ATTENTION, "gathered", knn_attention_reference)
    monkeypatch.setitem(PAIRWISE_BCE, "fast", pairwise_sigmoid_bce_reference)


def test_training_step_fast_paths_compute_the_references_mathematics(monkeypatch):
    """A whole 3D training step in float64: loss and every parameter gradient with the fast
    paths (kNN without the exactness pass, embedding_bag gather, gathered attention, row
    convs) equal those of the references (exact kNN, k index_selects, plain kNN attention)
    to 1e-10 of the step's largest gradient entry: the same mathematics, only the order of
    the float sums differs."""
    loss_fast, grads_fast = _step(True, torch.float64)
    _use_references(monkeypatch)
    loss_ref, grads_ref = _step(False, torch.float64)
    assert loss_fast == pytest.approx(loss_ref, rel=1e-12)
    assert grads_fast.keys() == grads_ref.keys() and len(grads_ref) > 100
    largest = max(float(grad.abs().max()) for grad in grads_ref.values())
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fast[name], grad, rtol=1e-10, atol=1e-10 * largest, msg=name)


def test_training_step_fast_paths_in_float32(monkeypatch):
    """The same step in float32, as training runs it: the reordered float32 sums move the loss
    by under 1e-5 relative and each gradient by under 1e-3 of the largest entry (measured:
    1.3e-4 of it, mostly the attention's sums); the float64 test above shows that this is
    rounding, not another computation."""
    loss_fast, grads_fast = _step(True)
    _use_references(monkeypatch)
    loss_ref, grads_ref = _step(False)
    assert loss_fast == pytest.approx(loss_ref, rel=1e-5)
    assert grads_fast.keys() == grads_ref.keys() and len(grads_ref) > 100
    largest = max(float(grad.abs().max()) for grad in grads_ref.values())
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fast[name], grad, rtol=1e-3, atol=1e-3 * largest, msg=name)


def test_fast_knn_alone_leaves_a_training_step_unchanged():
    """On tie-free geometry the kNN fast path changes nothing: identical loss and gradients."""
    loss_fast, grads_fast = _step(True)
    loss_exact, grads_exact = _step(False)
    assert loss_fast == loss_exact
    assert all(torch.equal(grads_fast[name], grad) for name, grad in grads_exact.items())


def test_2d_training_step_fast_paths_compute_the_references_mathematics(monkeypatch):
    """A whole 2D training step (point-sampled losses, matching on sampled points, deep
    supervision) in float64: loss and every gradient with the fast paths equal those of the
    references to 1e-10 of the largest gradient entry."""
    loss_fast, grads_fast = _step_2d()
    _use_references(monkeypatch)
    loss_ref, grads_ref = _step_2d()
    assert loss_fast == pytest.approx(loss_ref, rel=1e-12)
    assert grads_fast.keys() == grads_ref.keys() and len(grads_ref) > 50
    largest = max(float(grad.abs().max()) for grad in grads_ref.values())
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fast[name], grad, rtol=1e-10, atol=1e-10 * largest, msg=name)


def test_fused_adamw_matches_the_reference_loop():
    """The fused AdamW makes the reference's updates (float64, 1e-12): ODIN's parameter groups
    (backbone lr x0.1, no decay on norms / embeddings), a learning-rate drop, a step where the
    3D layers get no gradient (a 2D step); a reference optimiser state (an older checkpoint)
    loads into the fused one and continues alike."""
    config = OptimConfig(lr=1e-3, warmup_steps=0, lr_drops=(3,))
    models = {impl: _tiny_model().double() for impl in ("fused", "reference")}
    optimizers = {impl: build_optimizer(model, config, impl=impl) for impl, model in models.items()}
    gen = torch.Generator().manual_seed(10)
    for step in range(6):
        grads = [torch.randn(p.shape, generator=gen, dtype=torch.float64)
                 for p in models["reference"].parameters()]
        for impl, model in models.items():
            for (name, param), grad in zip(model.named_parameters(), grads):
                param.grad = None if step == 2 and "fusion" in name else grad.clone()
            set_learning_rate(optimizers[impl], step, config)
            optimizers[impl].step()
        if step == 3:  # resume the fused run from the reference's state
            models["fused"].load_state_dict(models["reference"].state_dict())
            # a copy, as from a file (a loaded state shares the tensors it was given)
            load_optimizer_state(optimizers["fused"], copy.deepcopy(optimizers["reference"].state_dict()))
            assert all(group["fused"] for group in optimizers["fused"].param_groups)
    for (name, fused), reference in zip(models["fused"].named_parameters(), models["reference"].parameters()):
        torch.testing.assert_close(fused, reference, rtol=1e-12, atol=1e-15, msg=name)
    assert set(ADAMW_IMPLEMENTATIONS) == {"fused", "reference"}
    assert optimizers["fused"].defaults["fused"] and not optimizers["reference"].defaults["fused"]
