"""Official parity on the cases the first fixture misses (tests/fixtures/README.md, "Cases"):
a batch of three scenes of one 240x320 view each, padded to 256x320 -- a real-size ScanNet
frame with depth holes, an exact lattice plane whose kNN distances tie at the k-th place, and
a near plane whose stride-16 and stride-32 levels have fewer voxels than k = 8
(tests/official_cases.py) -- run by the official code (make_case_fixtures.py) in float32 and
again in float64. Our model in official token mode, with the official weights converted into
it, must give:

- every stride's unprojected xyz and voxel partition of the three scenes;
- the official kNN lists in every row (odinseg.geometry.knnquery): the heap's choice where
  the k-th distance ties with the (k+1)-th (on the lattice the lowest-index rule differs),
  the fill on the short levels (the scene's own first voxel, in a batch: not the batch's);
- the pixel decoder's stride-8 CrossViewPAnet on the batch at stride 8 (1190 + 1201 + 21
  voxels) and at stride 32 (80 + 80 + 4 voxels) at every stored voxel, and the official kNN
  interpolation where a scene has fewer source voxels than k: the ghost-point interpolation
  from strides 16 and 32 onto the stride-4 voxels (transfer_to_targets) and the mask
  decoder's attention-mask weights from five target voxels; all to the bounds of
  tests/test_official_parity.py (float32 3e-5 abs, float64 1e-9 relative).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from odinseg.geometry import interpolate_idw, knn
from odinseg.model import convert, mask_decoder
from odinseg.model.batch import SceneBatch
from odinseg.model.mask_decoder import attention_mask_3d
from odinseg.model.target import build_targets, transfer_to_targets
from tests import official_cases as cases
from tests.test_official_parity import FIXTURE, FLOAT64_REL, _load, assert_matches, converted_model

FIXTURES = Path(__file__).parent / "fixtures"
NAMES = {4: "res2", 8: "res3", 16: "res4", 32: "res5"}
FEATURE_SEEDS = {8: 108, 32: 132}  # make_case_fixtures.py
INTERP_SEEDS = {16: 116, 32: 132}


@pytest.fixture(scope="module", params=["float32", "float64"])
def case(request):
    """(official case tensors, our model and its levels) in one precision."""
    dtype = getattr(torch, request.param)
    tensors, meta = _load(FIXTURES / f"odin_official_cases_{request.param}.safetensors")
    assert meta["dtype"] == str(dtype) and meta["official_commit"] == "9c67a0b09f18715e1333b3c379964e2eb7b05ffd"
    model = converted_model(_load(FIXTURE)[0], dtype)
    layer = {k[len("official."):]: v for k, v in _load(FIXTURES / "odin_official_cases_float32.safetensors")[0].items()
             if k.startswith("official.")}  # the cases' cross-view layer, in the pixel decoder's stride-8 slot
    state, report = convert.convert_odin(layer, model)
    assert len(state) == len(layer) and not report.unexpected and not report.mismatched
    model.load_state_dict({**model.state_dict(), **{k: v.to(dtype) for k, v in state.items()}})
    scenes = cases.scenes()
    batch = SceneBatch(rgb=torch.zeros(3, 3, cases.H, cases.W, dtype=torch.uint8),
                       depth=torch.cat([s[0] for s in scenes]).to(dtype) / 1000,
                       intrinsics=torch.cat([s[1] for s in scenes]).to(dtype),
                       cam_to_world=torch.cat([s[2] for s in scenes]).to(dtype), view_offsets=torch.tensor([0, 1, 2, 3]))
    levels, _, _ = model._levels(batch, cases.PADDED)
    return tensors, model, levels


def test_levels_match_in_both_scenes(case):
    tensors, _, levels = case
    for stride, name in NAMES.items():
        level = levels[stride]
        if stride != 4:  # the fixture keeps only the partition at stride 4
            assert_matches(level.pixel_xyz, tensors[f"xyz_{name}"], name)
        official = tensors[f"p2v_{name}"].long()  # [B, h*w], voxel ids local to each scene
        for b in range(3):
            rows = slice(int(level.pixel_offsets[b]), int(level.pixel_offsets[b + 1]))
            local = level.pixel_to_voxel[rows] - level.voxel_offsets[b]
            assert torch.equal(local, official[b]), (name, b)  # same voxels in the same (official) order
    assert levels[32].voxel_offsets.diff().tolist() == [80, 80, 4]
    assert levels[16].voxel_offsets.diff().tolist() == [299, 301, 7]  # the near plane's short levels


def _tied_at_k(xyz: torch.Tensor, offsets: torch.Tensor, k: int) -> torch.Tensor:
    """[N] bool: the voxel's k-th and (k+1)-th distances within its scene are equal (float64
    keys of exact coordinates; False where the scene has k voxels or fewer)."""
    tied = torch.zeros(len(xyz), dtype=torch.bool)
    for start, end in zip(offsets.tolist(), offsets.tolist()[1:]):
        if end - start > k:
            keys = torch.cdist(xyz[start:end].double(), xyz[start:end].double()).square().sort(1).values
            tied[start:end] = keys[:, k - 1] == keys[:, k]
    return tied


def _same_sets(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """[N] bool: row n of a and of b hold the same indices (with multiplicity)."""
    return (a.sort(1).values == b.sort(1).values).all(1)


@pytest.mark.parametrize("stride", [8, 32])
def test_neighbour_lists_are_the_official_knn(case, stride):
    """Every list is the official kernel's, ties included; the lowest-index rule (ours, the
    default mode) keeps other tied voxels on the lattice."""
    tensors, _, levels = case
    level = levels[stride]
    ours, theirs = level.neighbors(8), tensors[f"s{stride}.knn"].long()
    assert ours.shape == theirs.shape and _same_sets(ours, theirs).all()
    lowest = knn(level.voxel_xyz, level.voxel_xyz, 8, query_offsets=level.voxel_offsets,
                 reference_offsets=level.voxel_offsets)[1]
    tied = _tied_at_k(level.voxel_xyz, level.voxel_offsets, 8)
    agree = _same_sets(lowest, theirs)
    full = (lowest >= 0).all(1)  # scenes of k voxels or more (the short ones: -1 against copies)
    assert agree[full & ~tied].all() and not agree[~full].any()
    if stride == 8:  # the lattice: exact ties decide membership, and the two rules differ there
        lattice = slice(int(level.voxel_offsets[1]), int(level.voxel_offsets[2]))
        assert tied[lattice].float().mean() > 0.9 and (~agree[lattice]).sum() > 100
    else:  # the near plane's 4 voxels: each list is the 4, then 4 copies of the scene's first voxel
        first = int(level.voxel_offsets[2])
        assert torch.equal(theirs[first:, 4:], torch.full((4, 4), first))


@pytest.mark.parametrize("stride", [8, 32])
def test_cross_view_layer_matches_everywhere(case, stride):
    tensors, model, levels = case
    level = levels[stride]
    maps = cases.feature_maps(stride, FEATURE_SEEDS[stride]).to(level.pixel_xyz.dtype)
    with torch.no_grad():
        out = model.decoder_fusion[2](maps, level)  # the cases' official layer
    # per voxel: the value at its first pixel (all its pixels hold it), the fixture's rows
    pixels = out.permute(0, 2, 3, 1).reshape(-1, out.shape[1])
    first = torch.full((level.num_voxels,), len(pixels)).scatter_reduce(
        0, level.pixel_to_voxel, torch.arange(len(pixels)), "amin")
    rows = tensors[f"s{stride}.rows"].long()
    assert_matches(pixels[first[rows]], tensors[f"s{stride}.output"], f"stride {stride}")
    lowest = dataclasses.replace(level, knn_rule="exact", _neighbors={})  # our rule, same voxels
    with torch.no_grad():
        out = model.decoder_fusion[2](maps, lowest).permute(0, 2, 3, 1).reshape(-1, out.shape[1])
    assert (out[first[rows]] - tensors[f"s{stride}.output"]).abs().max() > 1  # measured 3.4 / 2.3


@pytest.mark.parametrize("stride", [16, 32])
def test_interpolation_onto_targets_matches_the_official_interpolation(case, stride):
    """The pixel decoder's ghost-point interpolation (transfer_to_targets in official mode) from
    a level onto the stride-4 voxels: the near plane has 7 (stride 16) or 4 (stride 32) source
    voxels, so its lists end in copies of its first voxel at distance 1e5, which count in the
    official weights; the lattice's targets tie between source voxels."""
    tensors, _, levels = case
    source, dtype = levels[stride], levels[stride].voxel_xyz.dtype
    targets = build_targets(levels[4], points=None, point_offsets=None, segments=None, voxel_size=0.02,
                            dtype=dtype)
    maps = cases.feature_maps(stride, INTERP_SEEDS[stride])[:, :cases.INTERP_CHANNELS].to(dtype)
    feats = source.pool(source.maps_to_rows(maps))
    rows, expected = tensors[f"interp_s{stride}.rows"].long(), tensors[f"interp_s{stride}.output"]
    assert_matches(transfer_to_targets(targets, source, feats, 8)[rows], expected, f"stride {stride}")
    near = rows >= int(targets.voxel_offsets[2])
    exact = interpolate_idw(source.voxel_xyz, feats, targets.voxel_xyz, 8, src_offsets=source.voxel_offsets,
                            dst_offsets=targets.voxel_offsets)[rows]  # our rule: missing slots left out
    error = (exact - expected).abs().amax(1) / expected.abs().max()
    if dtype == torch.float64:  # the copies weigh ~1e-8 of the mix: visible only in float64, except
        # at targets on a source voxel (distance 0 dominates)
        assert (error[near] > 2 * FLOAT64_REL).float().mean() > 0.9  # measured 6e-9 to 2e-8
    lattice = ~near & (rows >= int(targets.voxel_offsets[1]))
    assert error[lattice].max() > 1e-2  # ties: another neighbour's feature


def test_attention_mask_interpolation_matches_the_official_one(case):
    """The mask decoder's attention-mask interpolation in official mode, from five target
    voxels (fewer than k) onto the near plane's stride-32, -16 and -8 voxels: the weights the
    decoder hands to ``attention_mask_3d`` mix the fixture's target logits as the official
    ``interpolate_feats_3d`` does (the three missing slots: the first target voxel at 1e5)."""
    tensors, model, _ = case
    dtype = next(model.parameters()).dtype
    depth, K, pose = cases.near_scene()
    points = cases.near_target_voxels().to(dtype)
    batch = SceneBatch(rgb=torch.zeros(1, 3, cases.H, cases.W, dtype=torch.uint8), depth=depth.to(dtype) / 1000,
                       intrinsics=K.to(dtype), cam_to_world=pose.to(dtype), view_offsets=torch.tensor([0, 1]),
                       points=points, point_offsets=torch.tensor([0, len(points)]))
    seen = {}

    def recording(logits, voxel_to_token, interpolation, rows, width):
        seen[len(interpolation[0])] = interpolation
        return attention_mask_3d(logits, voxel_to_token, interpolation, rows, width)

    with torch.no_grad(), pytest.MonkeyPatch.context() as patch:
        patch.setattr(mask_decoder, "attention_mask_3d", recording)
        out = model(batch)
    assert out.point_to_voxel[0].tolist() == [0, 1, 2, 3, 4]  # one target voxel per point, in order
    logits = cases.target_logits().to(dtype)
    for stride, voxels in ((32, 4), (16, 7), (8, 21)):
        local, weights = seen[voxels]
        mixed = (weights.to(dtype)[..., None] * logits[local]).sum(1)
        assert_matches(mixed, tensors[f"attn_s{stride}.output"], f"stride {stride}")
        assert (local[:, 5:] == 0).all() and (weights[:, 5:] > 0).all()  # the copies take part


