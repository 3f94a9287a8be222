"""ScanNet-layout reader/writer: round trips, analytic geometry, ScanNet's GT export, errors."""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from odinseg.data.classes import NYU40, scannet20
from odinseg.data.scannet import (
    LABEL_TSV_NAME,
    TSV_COLUMNS,
    read_label_tsv,
    read_mesh,
    read_scannet_points,
    read_scannet_scene,
    scannet_frame_ids,
    vertex_labels,
    write_benchmark_gt,
    write_label_tsv,
    write_scannet_scene,
)
from odinseg.data.scene import Scene
from odinseg.errors import InputError

V, H, W, M = 3, 6, 8, 30


def rotation(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def make_scene(frame_ids=(0, 20, 40), with_labels: bool = True) -> Scene:
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (len(frame_ids), 1, 1))
    for v in range(len(frame_ids)):
        poses[v, :3, :3] = rotation("z", 0.4 * v) @ rotation("x", -2.0)
        poses[v, :3, 3] = [0.5 * v, 1.0, 1.5]
    K = np.array([[7.0, 0.0, 3.5], [0.0, 6.5, 2.5], [0.0, 0.0, 1.0]])
    depth = rng.uniform(0.5, 4.0, (len(frame_ids), H, W)).astype(np.float32)
    depth[0, 0, :3] = 0  # holes
    # Vertex labels: 10 segments of 3 vertices, each segment inside one object.
    segments = np.arange(M) // 3
    seg_label = {0: (1, 1), 1: (1, 1), 2: (5, 2), 3: (5, 2), 4: (5, 3), 5: (7, 4), 6: (22, 5)}
    semantic_points = np.array([seg_label.get(s, (0, 0))[0] for s in segments])
    instance_points = np.array([seg_label.get(s, (0, 0))[1] for s in segments])
    normals = rng.normal(size=(M, 3))
    fields = dict(
        rgb=torch.from_numpy(rng.integers(0, 256, (len(frame_ids), 3, H, W), dtype=np.uint8)),
        depth=torch.from_numpy(depth),
        intrinsics=torch.from_numpy(np.tile(K, (len(frame_ids), 1, 1))),
        cam_to_world=torch.from_numpy(poses).float(),  # what a reader returns: float32
        points=torch.from_numpy(rng.uniform(-2, 2, (M, 3))).float(),  # a PLY mesh holds float32
        colors=torch.from_numpy(rng.integers(0, 256, (M, 3), dtype=np.uint8)),
        normals=torch.from_numpy(normals / np.linalg.norm(normals, axis=1, keepdims=True)),
        segments=torch.from_numpy(segments),
        frame_ids=list(frame_ids),
        classes=scannet20(),
    )
    if with_labels:
        ids = np.array([0, *scannet20().ids])
        fields.update(
            semantic=torch.from_numpy(ids[rng.integers(0, len(ids), (len(frame_ids), H, W))]),
            instance=torch.from_numpy(rng.integers(0, 300, (len(frame_ids), H, W))),
            semantic_points=torch.from_numpy(semantic_points),
            instance_points=torch.from_numpy(instance_points),
        )
    return Scene(**fields)


def write_dataset(tmp_path: Path, scene: Scene, name: str = "scene0001_00", **kwargs) -> Path:
    folder = write_scannet_scene(scene, tmp_path / name, **kwargs)
    write_label_tsv(tmp_path / LABEL_TSV_NAME, NYU40)
    return folder


def unproject(scene: Scene) -> np.ndarray:
    """World xyz [V,H,W,3] (float64) of every pixel; pixel centres at integer coordinates."""
    v, u = np.meshgrid(np.arange(scene.height), np.arange(scene.width), indexing="ij")
    out = []
    for i in range(scene.num_views):
        K = scene.intrinsics[i].double().numpy()
        pose = scene.cam_to_world[i].double().numpy()
        z = scene.depth[i].double().numpy()
        cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
        out.append(cam @ pose[:3, :3].T + pose[:3, 3])
    return np.stack(out)


# ----------------------------------------------------------------------------- round trips


def test_round_trip_png(tmp_path):
    scene = make_scene()
    folder = write_dataset(tmp_path, scene)
    back = read_scannet_scene(folder)
    assert back.scene_id == "scene0001_00" and back.frame_ids == [0, 20, 40]
    assert torch.equal(back.rgb, scene.rgb)
    assert (back.depth - scene.depth).abs().max() <= 0.0005 + 1e-6
    assert torch.equal(back.depth == 0, scene.depth == 0)
    assert torch.equal(back.cam_to_world, scene.cam_to_world)
    assert torch.allclose(back.intrinsics, scene.intrinsics)
    for name in ("semantic", "instance", "points", "colors", "normals", "segments",
                 "semantic_points", "instance_points"):
        assert torch.equal(getattr(back, name), getattr(scene, name)), name
    assert back.semantic.dtype == torch.int64 and back.points.dtype == torch.float32


def test_round_trip_jpg_and_no_labels(tmp_path):
    scene = make_scene(with_labels=False)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    smooth = torch.stack([u * 30, v * 40, u * 10 + v * 10]).to(torch.uint8)  # [3,H,W]
    scene = Scene(**{**scene.__dict__, "rgb": smooth.expand(V, 3, H, W).contiguous()})
    folder = write_scannet_scene(scene, tmp_path / "scene0002_00", color_format="jpg")
    assert (folder / "color" / "0.jpg").is_file()
    assert not (folder / "scene0002_00.aggregation.json").exists()
    back = read_scannet_scene(folder)  # no labels: no tsv needed
    assert back.semantic is None and back.semantic_points is None
    assert torch.equal(back.segments, scene.segments)
    assert (back.rgb.float() - scene.rgb.float()).abs().mean() < 8  # lossy


def test_segments_derived_when_absent(tmp_path):
    scene = make_scene()
    scene = Scene(**{**scene.__dict__, "segments": None})
    folder = write_dataset(tmp_path, scene)
    back = read_scannet_scene(folder)
    assert torch.equal(back.semantic_points, scene.semantic_points)
    assert torch.equal(back.instance_points, scene.instance_points)
    # one segment per labelled object (plus one for the unlabelled rest)
    assert len(torch.unique(back.segments)) == 6


def test_load_options(tmp_path):
    folder = write_dataset(tmp_path, make_scene(frame_ids=(0, 20, 40, 60)))
    assert read_scannet_scene(folder, frame_stride=2).frame_ids == [0, 40]
    assert read_scannet_scene(folder, max_frames=3).frame_ids == [0, 20, 40]
    bare = read_scannet_scene(folder, load_labels=False, load_mesh=False)
    assert bare.semantic is None and bare.points is None


VIEW_FIELDS = ("rgb", "depth", "intrinsics", "cam_to_world", "semantic", "instance")
POINT_FIELDS = ("points", "colors", "normals", "segments", "semantic_points", "instance_points")


@pytest.mark.parametrize("options", [{}, {"image_size": (12, 16), "inpaint_depth": True}, {"frame_stride": 2}])
def test_reading_some_frames_equals_selecting_them(tmp_path, options):
    # a training sample reads only its frames: the same views as reading the whole scene
    folder = write_dataset(tmp_path, make_scene(frame_ids=(0, 20, 40, 60)))
    whole = read_scannet_scene(folder, **options)
    assert scannet_frame_ids(folder, frame_stride=options.get("frame_stride", 1)) == whole.frame_ids
    positions = [len(whole.frame_ids) - 1, 0, len(whole.frame_ids) - 1]  # any order, repeats
    part = read_scannet_scene(folder, frames=[whole.frame_ids[v] for v in positions], **options)
    expected = whole.select_views(positions)
    assert part.frame_ids == expected.frame_ids and part.scene_id == expected.scene_id
    for name in (*VIEW_FIELDS, *POINT_FIELDS):
        assert torch.equal(getattr(part, name), getattr(expected, name)), name
    points = read_scannet_points(folder)
    for name in POINT_FIELDS:
        assert torch.equal(points[name], getattr(whole, name)), name
    no_mesh = tmp_path / "scene0009_00"
    no_mesh.mkdir()
    assert read_scannet_points(no_mesh) == {}


def test_frames_option_errors(tmp_path):
    folder = write_dataset(tmp_path, make_scene(frame_ids=(0, 20, 40)))
    with pytest.raises(InputError, match=r"frames \[30\]: expected a non-empty list of the scene's frame "
                                         r"numbers \(3 frames at stride 1, 0\.\.40\)"):
        read_scannet_scene(folder, frames=[0, 30])
    with pytest.raises(InputError, match=r"frames \[20\]: expected .*at stride 2"):
        read_scannet_scene(folder, frames=[20], frame_stride=2)
    for frames, extra in (([], {}), ([0], {"max_frames": 1})):
        with pytest.raises(InputError, match="expected a non-empty list .* and no max_frames"):
            read_scannet_scene(folder, frames=frames, **extra)
    with pytest.raises(InputError, match="scene folder not found"):
        scannet_frame_ids(tmp_path / "missing")
    np.savetxt(folder / "pose" / "20.txt", np.full((4, 4), np.nan))
    with pytest.warns(UserWarning, match="skipping 1 frames"):
        assert scannet_frame_ids(folder) == [0, 40]
    with pytest.raises(InputError, match=r"20\.txt: frame 20 has a non-finite pose"):
        read_scannet_scene(folder, frames=[20])
    np.savetxt(folder / "pose" / "40.txt", 2 * np.eye(4))
    with pytest.raises(InputError, match=r"40\.txt: pose is not a rigid transform"):
        read_scannet_scene(folder, frames=[0, 40])


def test_analytic_unprojection(tmp_path):
    """Camera at t, rotated 90 deg about z, looking at a fronto-parallel plane 2 m away."""
    R = rotation("z", math.pi / 2)
    t = np.array([1.0, 2.0, 3.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, t
    K = np.array([[4.0, 0, 2.0], [0, 4.0, 2.0], [0, 0, 1]])
    scene = Scene(rgb=torch.zeros(1, 3, 5, 5, dtype=torch.uint8), depth=torch.full((1, 5, 5), 2.0),
                  intrinsics=torch.from_numpy(K[None]), cam_to_world=torch.from_numpy(pose[None]))
    back = read_scannet_scene(write_scannet_scene(scene, tmp_path / "plane"))
    xyz = unproject(back)[0]
    # Centre pixel (2,2): camera (0,0,2) -> world t + 2 * R[:,2] = (1,2,5).
    np.testing.assert_allclose(xyz[2, 2], [1.0, 2.0, 5.0], atol=1e-6)
    # Pixel (u=0, v=0): camera (-1,-1,2); R maps (x,y,z) -> (-y,x,z): world (1+1, 2-1, 5).
    np.testing.assert_allclose(xyz[0, 0], [2.0, 1.0, 5.0], atol=1e-6)
    # Pixel (u=4, v=1): camera (1,-0.5,2) -> (0.5, 1, 2) + t.
    np.testing.assert_allclose(xyz[1, 4], [1.5, 3.0, 5.0], atol=1e-6)
    # The model's unprojection agrees on the scene as read.
    from odinseg.geometry import unproject as model_unproject

    points, valid = model_unproject(back.depth, back.intrinsics, back.cam_to_world)
    assert valid.all()
    np.testing.assert_allclose(points[0].double().numpy(), xyz, atol=1e-5)


def test_color_larger_than_depth_is_resized_and_k_scaled(tmp_path):
    scene = make_scene(with_labels=False)
    folder = write_scannet_scene(scene, tmp_path / "scene0003_00")
    # Replace colour by a 2x nearest upsampling; area-resizing back recovers it exactly.
    for v, frame in enumerate(scene.frame_ids):
        big = np.repeat(np.repeat(scene.rgb[v].permute(1, 2, 0).numpy(), 2, 0), 2, 1)
        Image.fromarray(big).save(folder / "color" / f"{frame}.png")
    # Only the colour intrinsics (at 2x resolution, pixel centres at integers).
    K = scene.intrinsics[0].double().numpy()
    K_color = np.eye(4)
    K_color[:3, :3] = [[2 * K[0, 0], 0, 2 * K[0, 2] + 0.5], [0, 2 * K[1, 1], 2 * K[1, 2] + 0.5], [0, 0, 1]]
    np.savetxt(folder / "intrinsic" / "intrinsic_color.txt", K_color)
    (folder / "intrinsic" / "intrinsic_depth.txt").unlink()
    back = read_scannet_scene(folder)
    assert back.height == H and back.width == W
    assert torch.equal(back.rgb, scene.rgb)
    np.testing.assert_allclose(back.intrinsics[0].numpy(), K, atol=1e-5)
    part = read_scannet_scene(folder, frames=[40, 0])  # some frames: the same resize and K
    assert torch.equal(part.rgb, scene.rgb[[2, 0]]) and torch.equal(part.intrinsics, back.intrinsics[[2, 0]])
    # With intrinsic_depth.txt present, it is the K (the depth camera's own).
    K_depth = np.eye(4)
    K_depth[:3, :3] = [[9.0, 0, 3.0], [0, 9.0, 2.0], [0, 0, 1]]
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt", K_depth)
    np.testing.assert_allclose(read_scannet_scene(folder).intrinsics[0].numpy(), K_depth[:3, :3])


def test_image_size_resizes_views_and_intrinsics(tmp_path):
    scene = make_scene()
    folder = write_dataset(tmp_path, scene)
    small = read_scannet_scene(folder, image_size=(3, 4))
    assert small.rgb.shape == (3, 3, 3, 4) and small.semantic.shape == (3, 3, 4)
    K = scene.intrinsics[0].double().numpy()
    expected = [[K[0, 0] / 2, 0, (K[0, 2] + 0.5) / 2 - 0.5], [0, K[1, 1] / 2, (K[1, 2] + 0.5) / 2 - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(small.intrinsics[0].numpy(), expected, atol=1e-6)
    # Nearest (pixel-centre exact) sampling: small pixel (i, j) takes full pixel (2i+1, 2j+1).
    full = read_scannet_scene(folder)
    assert torch.equal(small.depth, full.depth[:, 1::2, 1::2])
    assert torch.equal(small.semantic, scene.semantic[:, 1::2, 1::2])
    # The scaled K puts small pixel (i, j) at full-resolution position (2j + 0.5, 2i + 0.5).
    v, u = np.meshgrid(2 * np.arange(3) + 0.5, 2 * np.arange(4) + 0.5, indexing="ij")
    z = small.depth.double().numpy()
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    poses = small.cam_to_world.double().numpy()
    world = np.einsum("vij,vhwj->vhwi", poses[:, :3, :3], cam) + poses[:, None, None, :3, 3]
    np.testing.assert_allclose(unproject(small), world, atol=1e-4)


def test_inpaint_option(tmp_path):
    scene = make_scene(with_labels=False)
    depth = scene.depth.clone()
    depth[2] = 0
    folder = write_scannet_scene(Scene(**{**scene.__dict__, "depth": depth}), tmp_path / "scene0004_00")
    with pytest.warns(UserWarning, match=r"frames \[40\] have no depth reading"):
        back = read_scannet_scene(folder, inpaint_depth=True)
    plain = read_scannet_scene(folder)
    assert (back.depth[0] > 0).all() and (plain.depth[0] == 0).any()
    valid = plain.depth > 0
    assert torch.equal(back.depth[valid], plain.depth[valid])
    assert (back.depth[2] == 0).all()


def test_non_finite_poses_are_skipped(tmp_path):
    folder = write_dataset(tmp_path, make_scene(frame_ids=(0, 20, 40, 60)))
    np.savetxt(folder / "pose" / "20.txt", np.full((4, 4), -np.inf))
    with pytest.warns(UserWarning, match=r"skipping 1 frames with non-finite poses: 20"):
        scene = read_scannet_scene(folder)
    assert scene.frame_ids == [0, 40, 60]
    for frame in (0, 40, 60):
        np.savetxt(folder / "pose" / f"{frame}.txt", np.full((4, 4), -np.inf))
    with pytest.warns(UserWarning), pytest.raises(InputError, match="no frame with a finite camera pose"):
        read_scannet_scene(folder)


def test_frame_listing_is_reused_until_the_folder_changes(tmp_path, monkeypatch):
    folder = write_dataset(tmp_path, make_scene(frame_ids=(0, 20, 40)))
    frame_dirs = [folder / sub for sub in ("color", "depth", "pose")]
    listed = []
    real_listdir = os.listdir
    def listdir(path):  # the frame folders' listings; intrinsic/ and the mesh lookup list too
        if Path(path) in frame_dirs:
            listed.append(Path(path))
        return real_listdir(path)

    monkeypatch.setattr(os, "listdir", listdir)
    an_hour_ago = time.time() - 3600
    for directory in frame_dirs:
        os.utime(directory, (an_hour_ago, an_hour_ago))
    first = read_scannet_scene(folder, frames=[20])
    assert sorted(listed) == sorted(frame_dirs)
    listed.clear()
    again = read_scannet_scene(folder, frames=[20])
    assert listed == [] and torch.equal(again.depth, first.depth)
    assert scannet_frame_ids(folder) == [0, 20, 40] and listed == []
    # a new frame changes the folders' mtimes: listed again, and seen
    for sub, name in (("color", "{}.png"), ("depth", "{}.png"), ("pose", "{}.txt")):
        shutil.copy(folder / sub / name.format(40), folder / sub / name.format(60))
    assert scannet_frame_ids(folder) == [0, 20, 40, 60]
    assert sorted(listed) == sorted(frame_dirs)
    # changed just now: a listing this fresh is not kept, as a coarse clock could hide a change
    listed.clear()
    (folder / "pose" / "60.txt").unlink()
    with pytest.raises(InputError, match=r"mismatched frame counts \(color/ 4, depth/ 4, pose/ 3\)"):
        scannet_frame_ids(folder)
    shutil.copy(folder / "pose" / "40.txt", folder / "pose" / "60.txt")
    listed.clear()
    scannet_frame_ids(folder)
    scannet_frame_ids(folder)
    assert len(listed) == 6


# ----------------------------------------------------------------------------- labels as ScanNet


def scannet_like_tsv(path: Path) -> Path:
    """A tsv whose ids differ from nyu40 ids, as in ScanNet's own file."""
    rows = [(1, "wall", 1), (2, "office chair", 5), (5, "chair", 5), (7, "table", 7), (40, "ceiling", 22)]
    with open(path, "w") as file:
        file.write("\t".join(TSV_COLUMNS) + "\n")
        for tsv_id, raw, nyu in rows:
            values = {"id": tsv_id, "raw_category": raw, "category": raw, "nyu40id": nyu}
            file.write("\t".join(str(values.get(c, "")) for c in TSV_COLUMNS) + "\n")
    return path


def test_vertex_labels_follow_scannet_export(tmp_path):
    segments = np.array([10, 10, 11, 12, 12, 13, 14, 15])
    aggregation = {"segGroups": [
        {"id": 0, "objectId": 0, "label": "office chair", "segments": [10, 11]},
        {"id": 1, "objectId": 1, "label": "table", "segments": [12]},
        {"id": 2, "objectId": 2, "label": "ceiling", "segments": [13, 11]},  # overlaps segment 11
        {"id": 3, "objectId": 3, "label": "office chair", "segments": [14, 13]},  # overlaps 13
    ]}
    path = tmp_path / "agg.json"
    path.write_text(json.dumps(aggregation))
    label_map = read_label_tsv(scannet_like_tsv(tmp_path / "labels.tsv"))
    assert label_map == {"wall": 1, "office chair": 5, "chair": 5, "table": 7, "ceiling": 22}
    semantic, instance = vertex_labels(segments, path, label_map)
    # Hand-computed as ScanNet's export does it: instances per group in file order (later
    # groups win), semantics per raw label in order of first appearance (so segment 13 keeps
    # 'ceiling' although the later 'office chair' group also lists it); 0 = unannotated.
    np.testing.assert_array_equal(instance, [1, 1, 3, 2, 2, 4, 4, 0])
    np.testing.assert_array_equal(semantic, [5, 5, 22, 7, 7, 22, 5, 0])
    assert read_label_tsv(tmp_path / "labels.tsv", "id")["office chair"] == 2


def test_label_filt_maps_tsv_ids_to_nyu40(tmp_path):
    scene = make_scene(with_labels=False)
    folder = write_scannet_scene(scene, tmp_path / "scene0005_00")
    (folder / "label-filt").mkdir()
    label = np.zeros((H, W), dtype=np.uint16)
    label[0, :4] = 2      # office chair -> nyu40 5
    label[1, :4] = 40     # ceiling -> 22
    label[2, 0] = 999     # not in the tsv
    for frame in scene.frame_ids:
        Image.fromarray(label).save(folder / "label-filt" / f"{frame}.png")
    scannet_like_tsv(folder / LABEL_TSV_NAME)
    with pytest.warns(UserWarning, match=r"label ids \[999\] are not in the label tsv"):
        back = read_scannet_scene(folder)
    assert (back.semantic[:, 0, :4] == 5).all() and (back.semantic[:, 1, :4] == 22).all()
    assert back.semantic[0, 2, 0] == 0 and back.semantic.sum() == V * (4 * 5 + 4 * 22)
    with pytest.warns(UserWarning, match="999"):
        id_scene = read_scannet_scene(folder, label_column="id")
    assert (id_scene.semantic[:, 0, :4] == 2).all()


def test_benchmark_gt(tmp_path):
    scene = make_scene()
    write_benchmark_gt(scene, tmp_path / "inst" / "s.txt", tmp_path / "sem" / "s.txt")
    instance = np.loadtxt(tmp_path / "inst" / "s.txt", dtype=np.int64)
    semantic = np.loadtxt(tmp_path / "sem" / "s.txt", dtype=np.int64)
    sem, inst = scene.semantic_points.numpy(), scene.instance_points.numpy()
    expected = [s * 1000 + i if i > 0 else 0 for s, i in zip(sem, inst)]
    np.testing.assert_array_equal(instance, expected)
    np.testing.assert_array_equal(semantic, sem)
    assert instance[0] == 1001 and instance[6] == 5002
    # Same values from the files on disk (segs + aggregation + tsv).
    back = read_scannet_scene(write_dataset(tmp_path, scene))
    write_benchmark_gt(back, tmp_path / "inst2.txt", None)
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "inst2.txt", dtype=np.int64), expected)


def test_tsv_written_with_scannet_columns(tmp_path):
    path = write_label_tsv(tmp_path / "t.tsv", scannet20())
    header, *rows = path.read_text().splitlines()
    assert tuple(header.split("\t")) == TSV_COLUMNS
    assert len(rows) == 20
    assert read_label_tsv(path) == {name: i for i, name in zip(scannet20().ids, scannet20().names)}


def test_mesh_normals_from_faces(tmp_path):
    from plyfile import PlyData, PlyElement

    vertex = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0), (5, 5, 5)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "m.ply"
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")]).write(str(path))
    xyz, rgb, normals = read_mesh(path)
    assert rgb is None and xyz.shape == (4, 3)
    np.testing.assert_allclose(normals, [[0, 0, 1]] * 3 + [[0, 0, 0]])


# ----------------------------------------------------------------------------- read errors


@pytest.fixture()
def folder(tmp_path) -> Path:
    return write_dataset(tmp_path, make_scene())


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda f: shutil.rmtree(f), r"scene0001_00: scene folder not found"),
        (lambda f: shutil.rmtree(f / "depth"), r"depth: folder not found"),
        (lambda f: (f / "depth" / "20.png").unlink(), r"depth: mismatched frame counts \(color/ 3, depth/ 2, pose/ 3\); frames \[20\]"),
        (lambda f: _truncate(f / "color" / "20.png"), r"color/20.png: unreadable or truncated image"),
        (lambda f: (f / "color" / "0.png").write_bytes(b"not an image"), r"color/0.png: unreadable or truncated image"),
        (lambda f: _truncate(f / "depth" / "40.png"), r"depth/40.png: unreadable or truncated image"),
        (lambda f: Image.fromarray(np.zeros((H, W), np.uint8)).save(f / "depth" / "0.png"), r"depth/0.png: depth png must be 16-bit"),
        (lambda f: Image.fromarray(np.zeros((H + 1, W), np.uint16)).save(f / "depth" / "20.png"), r"depth/20.png: size 8x7 differs"),
        (lambda f: np.savetxt(f / "pose" / "0.txt", np.eye(4)[:3]), r"pose/0.txt: expected a 4x4 matrix, got shape \[3, 4\]"),
        (lambda f: (f / "pose" / "0.txt").write_text("1 2 x\n"), r"pose/0.txt: not a numeric matrix"),
        (lambda f: np.savetxt(f / "pose" / "20.txt", np.diag([2.0, 1, 1, 1])), r"pose/20.txt: pose is not a rigid transform"),
        (lambda f: shutil.rmtree(f / "intrinsic"), r"intrinsic: needs intrinsic_depth.txt or intrinsic_color.txt"),
        (lambda f: (f.parent / LABEL_TSV_NAME).unlink(), r"has labels but no scannetv2-labels.combined.tsv"),
        (lambda f: (f / "label-filt" / "40.png").unlink(), r"label-filt/40.png: image not found"),
        (lambda f: _truncate(f / "scene0001_00_vh_clean_2.ply"), r"_vh_clean_2.ply: unreadable or truncated PLY"),
        (lambda f: (f / "scene0001_00_vh_clean_2.0.010000.segs.json").write_text('{"segIndices": [1, 2]}'), r"segs.json: 2 segIndices but the mesh has 30 vertices"),
        (lambda f: (f / "scene0001_00_vh_clean_2.0.010000.segs.json").unlink(), r"segs.json: needed by scene0001_00.aggregation.json"),
        (lambda f: (f / "scene0001_00.aggregation.json").write_text("{"), r"aggregation.json: not valid JSON"),
        (lambda f: (f / "scene0001_00.aggregation.json").write_text(json.dumps({"segGroups": [{"objectId": 0, "label": "spaceship", "segments": [0]}]})), r"aggregation.json: label 'spaceship' is not a raw_category"),
        (lambda f: (f / "scene0001_00.aggregation.json").write_text(json.dumps({"segGroups": [{"objectId": 0, "label": "wall", "segments": [99]}]})), r"aggregation.json: segments \[99\] of label 'wall' are not in segs.json"),
        (lambda f: (f.parent / LABEL_TSV_NAME).write_text("name\tother\nx\ty\n"), r"label tsv lacks columns"),
    ],
)
def test_read_errors_name_the_file(folder, damage, match):
    damage(folder)
    with pytest.raises(InputError, match=match):
        read_scannet_scene(folder)


def test_empty_folder_and_bad_arguments(tmp_path, folder):
    empty = tmp_path / "empty"
    for sub in ("color", "depth", "pose"):
        (empty / sub).mkdir(parents=True)
    with pytest.raises(InputError, match=r"color: no frames"):
        read_scannet_scene(empty)
    with pytest.raises(InputError, match="frame_stride"):
        read_scannet_scene(folder, frame_stride=0)
    with pytest.raises(InputError, match="max_frames"):
        read_scannet_scene(folder, max_frames=0)
    with pytest.raises(InputError, match="image_size"):
        read_scannet_scene(folder, image_size=(0, 4))
    with pytest.raises(InputError, match="label tsv not found"):
        read_scannet_scene(folder, label_tsv=tmp_path / "missing.tsv")


# ----------------------------------------------------------------------------- write errors


def test_write_errors(tmp_path):
    scene = make_scene()
    K = scene.intrinsics.clone()
    K[1, 0, 0] += 1
    with pytest.raises(InputError, match="one K per scene"):
        write_scannet_scene(Scene(**{**scene.__dict__, "intrinsics": K}), tmp_path / "a")
    far = scene.depth.clone()
    far[0, 3, 3] = 70.0
    with pytest.raises(InputError, match="exceeds what uint16"):
        write_scannet_scene(Scene(**{**scene.__dict__, "depth": far}), tmp_path / "b")
    semantic = scene.semantic_points.clone()
    semantic[-1] = 3  # labelled vertex without an instance
    with pytest.raises(InputError, match="both must be > 0 or both 0"):
        write_scannet_scene(Scene(**{**scene.__dict__, "semantic_points": semantic}), tmp_path / "c")
    segments = scene.segments.clone()
    segments[:] = 0  # one segment spanning every object
    with pytest.raises(InputError, match="span several"):
        write_scannet_scene(Scene(**{**scene.__dict__, "segments": segments}), tmp_path / "d")
    with pytest.raises(InputError, match="color_format"):
        write_scannet_scene(scene, tmp_path / "e", color_format="bmp")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_scannet_scene(scene, tmp_path / "ok")
