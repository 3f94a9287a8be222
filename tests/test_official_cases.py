"""Official parity on the cases the first fixture misses (tests/fixtures/README.md, "Cases"):
a batch of three scenes of one 240x320 view each, padded to 256x320 -- a real-size ScanNet
frame with depth holes, an exact lattice plane whose kNN distances tie at the k-th place, and
a near plane whose stride-16 and stride-32 levels have fewer voxels than k = 8
(tests/official_cases.py) -- run by the official code (make_case_fixtures.py) in float32 and
again in float64. Our model in official token mode, with the official weights converted into
it, must give:

- every stride's unprojected xyz and voxel partition of the three scenes;
- the official kNN lists: the same neighbours wherever the k-th distance does not tie with
  the (k+1)-th, the official fill on the short levels (the scene's own first voxel, in a
  batch: not the batch's), and where it ties the same distances (the official heap then
  keeps other tied voxels than our lowest indices; docs/geometry.md);
- the pixel decoder's stride-8 CrossViewPAnet on the batch at stride 8 (1190 + 1201 + 21
  voxels) and at stride 32 (80 + 80 + 4 voxels), at every stored voxel whose neighbour set is
  the official one, to the bounds of tests/test_official_parity.py (float32 3e-5 abs,
  float64 1e-9 relative).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from odinseg.model import convert
from odinseg.model.batch import SceneBatch
from tests import official_cases as cases
from tests.test_official_parity import FIXTURE, _load, assert_matches, converted_model

FIXTURES = Path(__file__).parent / "fixtures"
NAMES = {4: "res2", 8: "res3", 16: "res4", 32: "res5"}
FEATURE_SEEDS = {8: 108, 32: 132}  # make_case_fixtures.py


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


@pytest.mark.parametrize("stride", [8, 32])
def test_neighbour_lists_match_the_official_knn(case, stride):
    tensors, _, levels = case
    level = levels[stride]
    ours, theirs = level.neighbors(8), tensors[f"s{stride}.knn"].long()
    assert ours.shape == theirs.shape
    tied = _tied_at_k(level.voxel_xyz, level.voxel_offsets, 8)
    same = torch.tensor([set(a) == set(b) for a, b in zip(ours.tolist(), theirs.tolist())])
    assert same[~tied].all()
    # where the k-th distance ties the sets may differ, but hold the same distances
    distance = (level.voxel_xyz[ours] - level.voxel_xyz[:, None]).square().sum(-1).sort(1).values
    official = (level.voxel_xyz[theirs] - level.voxel_xyz[:, None]).square().sum(-1).sort(1).values
    assert torch.equal(distance, official)
    if stride == 8:  # the lattice: exact ties decide membership, and the two rules differ
        lattice = slice(int(level.voxel_offsets[1]), int(level.voxel_offsets[2]))
        assert tied[lattice].float().mean() > 0.9 and (~same[lattice]).sum() >= 1
    else:  # the near plane's 4 voxels: each list is the 4, then 4 copies of the scene's first voxel
        first = int(level.voxel_offsets[2])
        assert torch.equal(theirs[first:, 4:], torch.full((4, 4), first))
        assert torch.equal(ours[first:].sort(1).values, theirs[first:].sort(1).values)  # our official fill


@pytest.mark.parametrize("stride", [8, 32])
def test_cross_view_layer_matches_where_the_neighbours_agree(case, stride):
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
    ours_lists, official_lists = level.neighbors(8)[rows], tensors[f"s{stride}.knn"].long()[rows]
    agree = torch.tensor([set(a) == set(b) for a, b in zip(ours_lists.tolist(), official_lists.tolist())])
    assert_matches(pixels[first[rows]][agree], tensors[f"s{stride}.output"][agree], f"stride {stride}")
    # the real-size scene and the near plane (its short lists included) agree everywhere, the
    # lattice where no tie decides
    lattice = (rows >= int(level.voxel_offsets[1])) & (rows < int(level.voxel_offsets[2]))
    assert agree[~lattice].all() and agree.float().mean() > 0.5
