"""``odinseg segment`` at the sizes users' devices write, through every reader and output.

ScanNet's own sizes (480x640 depth under 968x1296 colour), a portrait plain folder with one
view, an odd-sized ``.sens`` and a phone photo with an EXIF orientation: each runs the shipped
model at its default short edge and must write every output with the input's geometry.
(Before the overlay fix, every frame at least 480 px wide crashed in OpenCV after the model ran.)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image
from plyfile import PlyData

from odinseg.cli import main
from odinseg.data.scannet import write_scannet_scene
from odinseg.data.scene import Scene
from odinseg.data.sens import write_sens
from odinseg.geometry.sensor_cloud import sensor_cloud
from odinseg.inference.overlay import LEGEND_WIDTH

sys.path.insert(0, str(Path(__file__).parent))
from test_geometry_sensor_cloud import room_views  # noqa: E402

SCENE_OUTPUTS = {"instances.ply", "semantic.ply", "predictions.json", "overlays", "viewer.html"}


def room(hw: tuple[int, int], num_views: int, *, mesh: bool = False) -> Scene:
    depth, K, poses, rgb = room_views(num_views=num_views, hw=hw, seed=3)
    fields = {}
    if mesh:  # mesh vertices: the scene's sensor cloud (a stand-in for *_vh_clean_2.ply)
        points, colors, normals = sensor_cloud(depth, K, poses, rgb, voxel_size=0.03)
        fields = {"points": points, "colors": colors, "normals": normals}
    return Scene(rgb=rgb, depth=depth, intrinsics=K, cam_to_world=poses, frame_ids=list(range(num_views)),
                 **fields)


def segment(args: list[str], capsys) -> str:
    assert main(["segment", *args, "--min-score", "0"]) == 0, capsys.readouterr().err
    return capsys.readouterr().out


def check_scene_outputs(out: Path, hw: tuple[int, int], num_views: int, num_points: int) -> dict:
    assert SCENE_OUTPUTS <= {p.name for p in out.iterdir()}
    predictions = json.loads((out / "predictions.json").read_text(encoding="utf-8"))
    assert predictions["num_views"] == num_views and predictions["num_points"] == num_points
    for ply in ("instances.ply", "semantic.ply"):
        assert PlyData.read(str(out / ply))["vertex"].count == num_points
    overlays = sorted((out / "overlays").iterdir())
    assert len(overlays) == num_views
    height, width = hw
    factor = max(1, -(-480 // width))  # frames narrower than 480 px are upscaled
    for path in overlays:
        image = cv2.imread(str(path))
        assert image.shape == (height * factor, width * factor + LEGEND_WIDTH, 3), path
    assert (out / "viewer.html").stat().st_size > 10_000
    return predictions


@pytest.mark.slow
def test_scannet_sizes_renamed_folder_with_spaces_and_non_ascii(tmp_path, capsys):
    scene = room((480, 640), 2, mesh=True)
    written = write_scannet_scene(scene, tmp_path / "scene0011_00", color_format="jpg")
    # colour as ScanNet records it: 1296x968 above the 640x480 depth, with its own K
    K_color = scene.intrinsics[0].double().numpy().copy()
    K_color[:2] *= np.array([[1296 / 640], [968 / 480]])
    K4 = np.eye(4)
    K4[:3, :3] = K_color
    np.savetxt(written / "intrinsic" / "intrinsic_color.txt", K4)
    for v in range(scene.num_views):
        big = cv2.resize(scene.rgb[v].permute(1, 2, 0).numpy(), (1296, 968), interpolation=cv2.INTER_LINEAR)
        Image.fromarray(big).save(written / "color" / f"{v}.jpg", quality=90)
    (tmp_path / "my scans").mkdir()
    folder = written.rename(tmp_path / "my scans" / "salle à manger")  # renamed by its user
    out = tmp_path / "sortie é" / "out"
    printed = segment([str(folder), "--out", str(out)], capsys)
    predictions = check_scene_outputs(out, (480, 640), 2, scene.points.shape[0])
    # the renamed folder kept its mesh, and says so
    assert f"targets: the {scene.points.shape[0]} vertices of {folder / 'scene0011_00_vh_clean_2.ply'}" in printed
    assert predictions["scene_id"] == "scene0011_00"
    lines = (out / "scannet" / "instance" / "scene0011_00.txt").read_text().splitlines()
    assert len(lines) == predictions["num_instances"] and lines[0].startswith("pred_mask/scene0011_00_0.txt ")
    mask = (out / "scannet" / "instance" / lines[0].split()[0]).read_text().split()
    assert len(mask) == scene.points.shape[0] and set(mask) <= {"0", "1"}
    semantic = (out / "scannet" / "semantic" / "scene0011_00.txt").read_text().split()
    assert len(semantic) == scene.points.shape[0]
    # --no-mesh: the sensor cloud, and the line says why
    printed = segment([str(folder), "--out", str(tmp_path / "cloud"), "--no-mesh"], capsys)
    assert "targets: the sensor point cloud in 2 cm voxels (--no-mesh)" in printed


def test_portrait_plain_folder_one_view_float_depth(tmp_path, capsys):
    scene = room((640, 480), 1)  # 480x640 turned: portrait
    folder = tmp_path / "capture"
    for sub in ("color", "depth", "pose"):
        (folder / sub).mkdir(parents=True)
    np.savetxt(folder / "intrinsics.txt", scene.intrinsics[0].numpy())
    Image.fromarray(scene.rgb[0].permute(1, 2, 0).numpy()).save(folder / "color" / "a.jpg", quality=90)
    np.save(folder / "depth" / "a.npy", scene.depth[0].numpy())  # float32 metres
    np.savetxt(folder / "pose" / "a.txt", scene.cam_to_world[0].numpy())
    out = tmp_path / "out"
    printed = segment([str(folder), "--out", str(out)], capsys)
    predictions = json.loads((out / "predictions.json").read_text())
    check_scene_outputs(out, (640, 480), 1, predictions["num_points"])
    assert predictions["num_points"] > 1000
    assert "targets: the sensor point cloud in 2 cm voxels (a plain input has no mesh)" in printed


def test_odd_size_sens(tmp_path, capsys):
    scene = room((481, 643), 2)
    sens = write_sens(scene, tmp_path / "odd.sens")
    out = tmp_path / "out"
    segment([str(sens), "--out", str(out)], capsys)
    predictions = json.loads((out / "predictions.json").read_text())
    check_scene_outputs(out, (481, 643), 2, predictions["num_points"])


def test_phone_photo_with_exif_orientation_is_segmented_upright(tmp_path, capsys):
    stored = cv2.resize(room((48, 64), 1).rgb[0].permute(1, 2, 0).numpy(), (1296, 968))
    exif = Image.Exif()
    exif[0x0112] = 6  # the camera was held upright: shown rotated 90 degrees clockwise
    Image.fromarray(stored).save(tmp_path / "IMG 0001.jpg", quality=90, exif=exif)
    out = tmp_path / "photo"
    segment([str(tmp_path / "IMG 0001.jpg"), "--out", str(out)], capsys)
    assert {p.name for p in out.iterdir()} == {"overlay.png", "instances.png", "semantic.png", "predictions.json"}
    instances = cv2.imread(str(out / "instances.png"), cv2.IMREAD_UNCHANGED)
    assert instances.shape == (1296, 968) and instances.dtype == np.uint16  # upright, full size
    assert cv2.imread(str(out / "overlay.png")).shape == (1296, 968 + LEGEND_WIDTH, 3)


def test_overlay_accepts_any_array_layout():
    from odinseg.inference.overlay import draw_instances

    rgb = torch.randint(0, 256, (3, 481, 643), dtype=torch.uint8)
    index = np.full((481, 643), -1, np.int64)
    index[100:300, 50:400] = 0
    index[350:, 500:] = 1
    contiguous = draw_instances(np.ascontiguousarray(rgb.permute(1, 2, 0).numpy()), index, ["a", "b"])
    for image in (rgb.permute(1, 2, 0).numpy(), rgb.numpy().transpose(1, 2, 0),
                  np.asfortranarray(rgb.permute(1, 2, 0).numpy())):
        np.testing.assert_array_equal(draw_instances(image, index, ["a", "b"]), contiguous)
    np.testing.assert_array_equal(draw_instances(rgb.permute(1, 2, 0).numpy(), index[:, ::1].T.T.copy(order="F"),
                                                 ["a", "b"]), contiguous)
    for bad, message in ((rgb.permute(1, 2, 0).numpy().astype(np.float32), "uint8"),
                         (rgb.numpy(), r"\[H,W,3\]")):
        with pytest.raises(ValueError, match=message):
            draw_instances(bad, index, ["a", "b"])
    with pytest.raises(ValueError, match="instance index 1 in the map, but only 1 instances"):
        draw_instances(rgb.permute(1, 2, 0).numpy(), index, ["a"])
