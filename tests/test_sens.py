"""ScanNet .sens: write a known scene with the tests' writer, read it back (streaming)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import torch

from odinseg.data.scene import Scene
from odinseg.data.sens import (
    SENS_VERSION,
    iter_sens_frames,
    read_sens,
    read_sens_header,
    write_sens,
)
from odinseg.errors import InputError

V, H, W = 4, 6, 8


def make_scene() -> Scene:
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (V, 1, 1))
    for v in range(V):
        c, s = np.cos(0.3 * v), np.sin(0.3 * v)
        poses[v, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        poses[v, :3, 3] = [v, -1.0, 0.25]
    depth = rng.uniform(0.3, 5.0, (V, H, W)).astype(np.float32)
    depth[1, 2:4, 2:4] = 0
    K = np.array([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]])
    return Scene(rgb=torch.from_numpy(rng.integers(0, 256, (V, 3, H, W), dtype=np.uint8)),
                 depth=torch.from_numpy(depth), intrinsics=torch.from_numpy(np.tile(K, (V, 1, 1))),
                 cam_to_world=torch.from_numpy(poses).float())  # .sens stores float32 poses


def header_bytes(version: int = SENS_VERSION, frames: int = 0) -> bytes:
    """An independent encoding of the header (field order as ScanNet's sensorData.h)."""
    name = b"test"
    K = np.eye(4, dtype="<f4").tobytes()
    return (struct.pack("<I", version) + struct.pack("<Q", len(name)) + name + K * 4
            + struct.pack("<ii", 2, 1) + struct.pack("<IIII", W, H, W, H) + struct.pack("<f", 1000.0)
            + struct.pack("<Q", frames))


def test_round_trip_png(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "scene0007_00.sens", color_format="png")
    back = read_sens(path)
    assert back.scene_id == "scene0007_00" and back.frame_ids == [0, 1, 2, 3]
    assert torch.equal(back.rgb, scene.rgb)
    assert (back.depth - scene.depth).abs().max() <= 0.0005 + 1e-6
    assert torch.equal(back.depth == 0, scene.depth == 0)
    assert torch.equal(back.cam_to_world, scene.cam_to_world)
    assert torch.allclose(back.intrinsics, scene.intrinsics)


def test_header_and_frame_layout(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "a.sens")
    data = path.read_bytes()
    # Parse with struct directly, field by field, independently of the reader.
    assert struct.unpack_from("<I", data, 0)[0] == 4
    (name_length,) = struct.unpack_from("<Q", data, 4)
    offset = 12 + name_length
    intrinsic_color = np.frombuffer(data, "<f4", 16, offset).reshape(4, 4)
    np.testing.assert_allclose(intrinsic_color[:3, :3], scene.intrinsics[0].numpy())
    offset += 4 * 64
    color_type, depth_type, cw, ch, dw, dh, shift, frames = struct.unpack_from("<iiIIIIfQ", data, offset)
    assert (color_type, depth_type, cw, ch, dw, dh, shift, frames) == (2, 1, W, H, W, H, 1000.0, V)
    offset += 36
    pose = np.frombuffer(data, "<f4", 16, offset).reshape(4, 4)
    np.testing.assert_array_equal(pose, scene.cam_to_world[0].numpy())
    _, _, color_size, depth_size = struct.unpack_from("<4Q", data, offset + 64)
    depth_offset = offset + 96 + color_size
    depth = np.frombuffer(zlib.decompress(data[depth_offset:depth_offset + depth_size]), "<u2").reshape(H, W)
    np.testing.assert_array_equal(depth, np.round(scene.depth[0].double().numpy() * 1000))
    header = read_sens_header(path)
    assert header.color_compression == "jpeg" and header.depth_compression == "zlib_ushort"
    assert header.color_size == (H, W) and header.num_frames == V and header.sensor_name == "odinseg"


def test_streaming_stride_and_max_frames(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "a.sens", color_format="png")
    frames = [frame for _, frame in iter_sens_frames(path, frame_stride=2)]
    assert [f.index for f in frames] == [0, 2]
    np.testing.assert_array_equal(frames[1].color, scene.rgb[2].permute(1, 2, 0).numpy())
    assert frames[1].depth.dtype == np.uint16
    assert read_sens(path, frame_stride=3).frame_ids == [0, 3]
    assert read_sens(path, max_frames=2).frame_ids == [0, 1]
    small = read_sens(path, image_size=(3, 4))
    assert small.rgb.shape == (V, 3, 3, 4)
    np.testing.assert_allclose(small.intrinsics[0, 0].numpy(), [3.0, 0, 1.5], atol=1e-6)


def test_max_frames_stops_reading(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "a.sens", color_format="png")
    # Corrupt the last frame's depth: reading only the first frames must not touch it.
    data = bytearray(path.read_bytes())
    data[-20:-8] = b"\x00" * 12
    path.write_bytes(bytes(data))
    assert read_sens(path, max_frames=2).num_views == 2
    with pytest.raises(InputError, match=r"frame 3: corrupt zlib depth"):
        read_sens(path)


def test_lost_tracking_frames_are_skipped(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "a.sens", lost_tracking=[1, 2])
    with pytest.warns(UserWarning, match=r"skipping 2 frames with non-finite poses: 1, 2"):
        back = read_sens(path)
    assert back.frame_ids == [0, 3]
    assert torch.equal(back.cam_to_world, scene.cam_to_world[[0, 3]])
    everything_lost = write_sens(scene, tmp_path / "b.sens", lost_tracking=range(V))
    with pytest.warns(UserWarning), pytest.raises(InputError, match="no frame with a finite camera pose"):
        read_sens(everything_lost)


def test_jpeg_colour_is_close(tmp_path):
    scene = make_scene()
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    smooth = torch.stack([u * 30, v * 40, u * 10 + v * 10]).to(torch.uint8).expand(V, 3, H, W).contiguous()
    scene = Scene(**{**scene.__dict__, "rgb": smooth})
    back = read_sens(write_sens(scene, tmp_path / "a.sens"))
    assert (back.rgb.float() - scene.rgb.float()).abs().mean() < 8


def test_truncated_and_corrupt_files(tmp_path):
    scene = make_scene()
    path = write_sens(scene, tmp_path / "a.sens", color_format="png")
    data = path.read_bytes()
    for cut, match in ((6, r"truncated .sens file \(header"), (14, r"truncated .sens file \(sensor name"),
                       (200, r"truncated .sens file \(calibration"),
                       (len(data) - 30, r"truncated .sens file \(frame 3 of 4")):
        (tmp_path / "t.sens").write_bytes(data[:cut])
        with pytest.raises(InputError, match=match):
            read_sens(tmp_path / "t.sens")
    # A truncated frame is caught even when the stride skips over it.
    (tmp_path / "t.sens").write_bytes(data[: len(data) - 30])
    with pytest.raises(InputError, match=r"t.sens: truncated .sens file \(frame 3 of 4 data\)"):
        list(iter_sens_frames(tmp_path / "t.sens", frame_stride=2))
    (tmp_path / "v.sens").write_bytes(header_bytes(version=3))
    with pytest.raises(InputError, match=r"v.sens: .sens version 3, expected 4"):
        read_sens(tmp_path / "v.sens")
    (tmp_path / "e.sens").write_bytes(header_bytes(frames=0))
    with pytest.raises(InputError, match=r"e.sens: .sens file has no frames"):
        read_sens(tmp_path / "e.sens")
    with pytest.raises(InputError, match=r"missing.sens: .sens file not found"):
        read_sens(tmp_path / "missing.sens")


def test_write_errors(tmp_path):
    scene = make_scene()
    with pytest.raises(InputError, match="color_format"):
        write_sens(scene, tmp_path / "a.sens", color_format="bmp")
    K = scene.intrinsics.clone()
    K[2, 0, 2] += 1
    with pytest.raises(InputError, match="one K"):
        write_sens(Scene(**{**scene.__dict__, "intrinsics": K}), tmp_path / "a.sens")
