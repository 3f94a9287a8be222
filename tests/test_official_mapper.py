"""The official ScanNet mapper's test-time resize and padding against ours, on one real-size
frame (480x640; tests/official_cases.py scannet_frame). The official side ran in the official
code (tests/fixtures/official_harness/make_mapper_fixture.py: the mapper's
build_transform_gen, detectron2's ResizeShortestEdge(320, 320, "choice") / ResizeTransform,
get_scannet_intrinsic, get_multiview_xyz's padding); ours is the ScanNet reader's resize
(odinseg.data.scannet.assemble_scene with image_size) at the size the Segmenter picks
(short_edge 240). Same size and padding; the pixels each takes differ, as pinned here and
written up in tests/fixtures/README.md ("Mapper"):

- depth: the official nearest resize (torch ``interpolate``, floor) keeps full-res pixel
  (2i, 2j); ours (cv2 INTER_NEAREST_EXACT) keeps (2i+1, 2j+1);
- intrinsics: the official ones are ScanNet's default camera divided by 2 (principal point
  159.75, 119.75: low-res pixel i looks along full-res pixel 2i, consistent with its depth);
  ours shift the principal point for pixel centres (159.5, 119.5: pixel i looks along 2i+0.5,
  half a full-res pixel from the depth sample it holds);
- colour: the official PIL bilinear (antialiased) resize against our 2x2 area mean.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from odinseg.data.scannet import assemble_scene
from odinseg.inference.api import SegmenterConfig, _resized_hw
from odinseg.model.odin import ODINConfig
from tests import official_cases as cases

FIXTURE = Path(__file__).parent / "fixtures" / "odin_official_mapper.safetensors"


@pytest.fixture(scope="module")
def frames():
    from safetensors import safe_open

    with safe_open(str(FIXTURE), framework="pt") as file:
        official = {k: file.get_tensor(k) for k in file.keys()}
        meta = file.metadata()
    rgb, depth_mm = cases.scannet_frame()
    size = _resized_hw(480, 640, SegmenterConfig().short_edge)
    ours = assemble_scene([{"color": rgb.numpy(), "depth": depth_mm.numpy() / 1000, "pose": np.eye(4), "frame_id": 0}],
                          np.array(cases.SCANNET_K), image_size=size, inpaint_depth=False, source="frame")
    return official, meta, ours, rgb, depth_mm


def test_size_and_padding_match(frames):
    official, meta, ours, _, _ = frames
    assert meta["official_commit"] == "9c67a0b09f18715e1333b3c379964e2eb7b05ffd"
    assert tuple(official["rgb"].shape) == (240, 320, 3) and tuple(ours.rgb.shape[-2:]) == (240, 320)
    divisibility = ODINConfig().size_divisibility
    padding = [-(-s // divisibility) * divisibility - s for s in ours.rgb.shape[-2:]]  # ODIN._normalise
    assert padding == official["padding"].tolist() == [16, 0]


def test_depth_samples_differ_by_one_full_res_pixel(frames):
    official, _, ours, _, depth_mm = frames
    assert torch.equal(official["depth_mm"].float(), depth_mm[0::2, 0::2])
    assert torch.equal(torch.round(ours.depth[0] * 1000), depth_mm[1::2, 1::2])


def test_intrinsics_differ_by_a_quarter_pixel(frames):
    official, _, ours, _, _ = frames
    K_official, K_ours = official["intrinsics"], ours.intrinsics[0].double()
    assert torch.allclose(K_official[[0, 1], [0, 1]], K_ours[[0, 1], [0, 1]], rtol=1e-7, atol=0)  # focal / 2
    torch.testing.assert_close(K_official[:2, 2], torch.tensor([159.75, 119.75], dtype=torch.float64), rtol=0, atol=0)
    torch.testing.assert_close(K_ours[:2, 2], torch.tensor([159.5, 119.5], dtype=torch.float64), rtol=0, atol=1e-4)


def test_colour_official_bilinear_against_our_area_mean(frames):
    official, _, ours, rgb, _ = frames
    box = rgb.double().reshape(240, 2, 320, 2, 3).mean((1, 3))  # 2x2 area mean, the reference for ours
    assert (ours.rgb[0].permute(1, 2, 0).double() - box).abs().max() <= 0.5 + 1e-9
    difference = (official["rgb"].double() - ours.rgb[0].permute(1, 2, 0).double()).abs()
    assert 0 < difference.mean() < 3 and difference.max() <= 16  # measured: mean 2.39, max 12 (of 255)
