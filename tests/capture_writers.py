"""Writers of capture formats for the reader tests, each built from the format's published
description (cited per writer), not from odinseg's readers; plus the analytic scene they
write and the comparison of a read-back Scene against it.

The scene is the box room of ``test_geometry_sensor_cloud.room_views`` (depth by exact ray
casting, OpenCV camera-to-world poses) with a smooth colour pattern (JPEG-friendly).
"""

from __future__ import annotations

import json
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))
from test_geometry_sensor_cloud import room_views  # noqa: E402


@dataclass
class Room:
    """V views: depth [V,H,W] float64 metres (0 = none), K [3,3] (pixel centres at integers),
    poses [V,4,4] OpenCV camera-to-world, rgb [V,H,W,3] uint8."""

    depth: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    rgb: np.ndarray

    @property
    def num_views(self) -> int:
        return len(self.depth)


def make_room(num_views: int = 3, hw=(24, 32), seed: int = 0) -> Room:
    depth, K, poses, _ = room_views(num_views=num_views, hw=hw, seed=seed)
    height, width = hw
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rgb = np.stack([np.stack([40 + 150 * u / width + 10 * i, 50 + 140 * v / height,
                              np.full(u.shape, 90.0 + 30 * i)], -1) for i in range(num_views)])
    return Room(depth.double().numpy(), K[0].double().numpy(), poses.double().numpy(),
                np.round(rgb).astype(np.uint8))


def world_points(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """[H,W] depth -> [H,W,3] world points (OpenCV pinhole, pixel centres at integers)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def assert_matches_room(scene, room: Room, *, views=None, color_atol: int = 0, point_atol: float = 1e-3,
                        valid_fraction: float = 1.0) -> None:
    """Every read view sees the same world points (within point_atol m) in the same colours."""
    views = list(range(room.num_views)) if views is None else list(views)
    assert scene.num_views == len(views)
    for v, source in enumerate(views):
        depth = scene.depth[v].double().numpy()
        expected_valid = room.depth[source] > 0
        valid = depth > 0
        assert (valid <= expected_valid).all()
        assert valid.sum() >= valid_fraction * expected_valid.sum()
        got = world_points(depth, scene.intrinsics[v].double().numpy(), scene.cam_to_world[v].double().numpy())
        want = world_points(room.depth[source], room.K, room.poses[source])
        assert np.abs(got - want)[valid].max() <= point_atol
        colors = scene.rgb[v].permute(1, 2, 0).numpy().astype(int)
        assert np.abs(colors - room.rgb[source].astype(int))[valid].max() <= color_atol


def write_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = array[..., ::-1] if array.ndim == 3 else array  # cv2 writes BGR
    assert cv2.imwrite(str(path), np.ascontiguousarray(image))


# Quality 100 without chroma subsampling: the smooth pattern survives within 2 levels.
JPEG = [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]


def write_jpg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), JPEG)


def depth_units(depth_m: np.ndarray, per_metre: float) -> np.ndarray:
    return np.round(depth_m * per_metre).astype(np.uint16)


# ------------------------------------------------------------------ nerfstudio


def opencv_pose_to_opengl(pose: np.ndarray) -> np.ndarray:
    """nerfstudio's camera axes are (right, up, back): columns x, -y, -z of the OpenCV pose."""
    gl = pose.copy()
    gl[:3, 1], gl[:3, 2] = -pose[:3, 1], -pose[:3, 2]
    return gl


def scaled_color(room: Room, i: int, scale: int) -> np.ndarray:
    """View i's colour at ``scale`` x the depth size (each pixel a scale x scale block)."""
    h, w = room.depth.shape[1:]
    return cv2.resize(room.rgb[i], (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)


def scaled_K(K: np.ndarray, scale: int) -> np.ndarray:
    """K of the same camera at ``scale`` x the resolution (pixel centres at integers)."""
    K = K.copy()
    K[0, 0] *= scale
    K[1, 1] *= scale
    K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    return K


def write_nerfstudio(room: Room, folder: Path, *, per_frame_intrinsics: bool = False,
                     depth_scale: float = 1000.0, color_scale: int = 1) -> Path:
    """docs.nerf.studio "Data conventions" / nerfstudio_dataparser: OpenGL camera-to-world
    ``transform_matrix``, ``fl_x fl_y cx cy w h`` (pixel centres at +0.5), ``file_path`` and
    ``depth_file_path`` relative to the JSON, depth in millimetres (at the LiDAR size when
    ``color_scale`` > 1, as Polycam exports). Frames listed in reverse order (the parser must
    sort by file name)."""
    h, w = room.depth.shape[1:]
    K = scaled_K(room.K, color_scale)
    intrinsics = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5,
                  "w": w * color_scale, "h": h * color_scale}
    frames = []
    for i in range(room.num_views):
        write_png(folder / "images" / f"frame_{i + 1:05d}.png", scaled_color(room, i, color_scale))
        write_png(folder / "depth" / f"frame_{i + 1:05d}.png", depth_units(room.depth[i], depth_scale))
        frame = {"file_path": f"images/frame_{i + 1:05d}.png", "depth_file_path": f"depth/frame_{i + 1:05d}.png",
                 "transform_matrix": opencv_pose_to_opengl(room.poses[i]).tolist()}
        if per_frame_intrinsics:
            frame.update(intrinsics)
        frames.append(frame)
    meta = {"camera_model": "OPENCV", "frames": frames[::-1]}
    if not per_frame_intrinsics:
        meta.update(intrinsics)
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder


# ------------------------------------------------------------------ TUM RGB-D


def write_tum(room: Room, folder: Path, *, color_times, depth_times, pose_times, poses_at) -> Path:
    """TUM RGB-D "File Formats" page: ``rgb.txt`` / ``depth.txt`` lines ``timestamp filename``
    after three ``#`` comment lines, depth 16-bit PNG at 5000 per metre, ``groundtruth.txt``
    lines ``timestamp tx ty tz qx qy qz qw`` (the colour camera's optical centre, camera-to-
    world). ``poses_at(t) -> [4,4]`` gives the ground-truth pose at time t."""
    folder.mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# file: 'synthetic'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'synthetic'", "# timestamp filename"]
    for i, (tc, td) in enumerate(zip(color_times, depth_times)):
        write_png(folder / "rgb" / f"{tc:.6f}.png", room.rgb[i])
        write_png(folder / "depth" / f"{td:.6f}.png", depth_units(room.depth[i], 5000.0))
        rgb_lines.append(f"{tc:.6f} rgb/{tc:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    gt_lines = ["# ground truth trajectory", "# file: 'synthetic'", "# timestamp tx ty tz qx qy qz qw"]
    for t in pose_times:
        pose = poses_at(t)
        q = Rotation.from_matrix(pose[:3, :3]).as_quat()  # scipy: x y z w
        gt_lines.append(f"{t:.4f} " + " ".join(f"{x:.9f}" for x in (*pose[:3, 3], *q)))
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return folder


# ------------------------------------------------------------------ Replica (NICE-SLAM)


def write_replica(room: Room, folder: Path, *, cam_params: bool = True) -> Path:
    """NICE-SLAM's Replica download: ``results/frame%06d.jpg``, ``results/depth%06d.png``
    (16-bit, 6553.5 per metre), ``traj.txt`` one row-major 4x4 camera-to-world per line, and
    ``cam_params.json`` ({"camera": {w, h, fx, fy, cx, cy, scale}}) one level up."""
    h, w = room.depth.shape[1:]
    for i in range(room.num_views):
        write_jpg(folder / "results" / f"frame{i:06d}.jpg", room.rgb[i])
        write_png(folder / "results" / f"depth{i:06d}.png", depth_units(room.depth[i], 6553.5))
    (folder / "traj.txt").write_text("".join(" ".join(f"{x:.12e}" for x in pose.reshape(-1)) + "\n"
                                             for pose in room.poses))
    if cam_params:
        camera = {"w": w, "h": h, "fx": room.K[0, 0], "fy": room.K[1, 1], "cx": room.K[0, 2],
                  "cy": room.K[1, 2], "scale": 6553.5}
        (folder.parent / "cam_params.json").write_text(json.dumps({"camera": camera}))
    return folder


# ------------------------------------------------------------------ ARKitScenes raw


def write_arkitscenes(room: Room, folder: Path, *, video_id: str = "41069025", start: float = 6845.8) -> Path:
    """ARKitScenes raw data (its DATA.md and tenFpsDataLoader): ``lowres_wide/<id>_<ts>.png``,
    ``lowres_depth/<id>_<ts>.png`` (uint16 mm), ``lowres_wide_intrinsics/<id>_<ts>.pincam``
    (``w h fx fy cx cy``), ``lowres_wide.traj`` lines ``ts rx ry rz tx ty tz`` = world-to-
    camera as an axis-angle rotation and a translation, at other stamps than the frames."""
    h, w = room.depth.shape[1:]
    lines = []
    for i in range(room.num_views):
        ts = f"{start + 0.1 * i:.3f}"
        write_png(folder / "lowres_wide" / f"{video_id}_{ts}.png", room.rgb[i])
        write_png(folder / "lowres_depth" / f"{video_id}_{ts}.png", depth_units(room.depth[i], 1000.0))
        (folder / "lowres_wide_intrinsics").mkdir(parents=True, exist_ok=True)
        (folder / "lowres_wide_intrinsics" / f"{video_id}_{ts}.pincam").write_text(
            f"{w} {h} {room.K[0, 0]} {room.K[1, 1]} {room.K[0, 2]} {room.K[1, 2]}\n")
        w2c = np.linalg.inv(room.poses[i])
        rotvec = Rotation.from_matrix(w2c[:3, :3]).as_rotvec()
        stamp = start + 0.1 * i + 0.0004  # the trajectory's clock is not the frames' to the ms
        lines.append(f"{stamp:.6f} " + " ".join(f"{x:.9f}" for x in (*rotvec, *w2c[:3, 3])))
    (folder / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    return folder


# ------------------------------------------------------------------ ScanNet++ iPhone


def write_scannetpp_iphone(room: Room, scene: Path, *, color_scale: int = 2) -> Path:
    """A ScanNet++ scene's ``iphone/`` as the toolkit's prepare_iphone_data.py leaves it:
    ``rgb/frame_%06d.jpg`` (the RGB size), ``depth/frame_%06d.png`` (uint16 mm, LiDAR size) and
    ``pose_intrinsic_imu.json`` {frame id: {"intrinsic": RGB 3x3, "aligned_pose": 4x4
    camera-to-world, "pose", "timestamp"}}; frames every 10th of the 60 fps video."""
    folder = scene / "iphone"
    K = scaled_K(room.K, color_scale)
    data = {}
    for i in range(room.num_views):
        name = f"frame_{10 * i:06d}"
        write_jpg(folder / "rgb" / f"{name}.jpg", scaled_color(room, i, color_scale))
        write_png(folder / "depth" / f"{name}.png", depth_units(room.depth[i], 1000.0))
        data[name] = {"timestamp": 0.166 * i, "intrinsic": K.tolist(), "aligned_pose": room.poses[i].tolist(),
                      "pose": room.poses[i].tolist()}
    (folder / "pose_intrinsic_imu.json").write_text(json.dumps(data))
    return scene


# ------------------------------------------------------------------ Record3D


def write_r3d(room: Room, path: Path, *, color_scale: int = 2) -> Path:
    """Record3D's .r3d export (a zip; as its exporter and nerfstudio's record3d_utils read
    it): ``metadata`` JSON with ``w h`` (RGB), ``dw dh`` (depth), ``K`` (9 floats, column-major,
    at the RGB size), ``poses`` [qx qy qz qw tx ty tz] camera-to-world in ARKit's OpenGL axes;
    ``rgbd/<i>.jpg`` colour at ``color_scale`` x the LiDAR size; ``rgbd/<i>.depth`` the
    LZFSE-compressed float32 [dh,dw] metres."""
    import lzfse

    h, w = room.depth.shape[1:]
    H, W = h * color_scale, w * color_scale
    K_rgb = scaled_K(room.K, color_scale)
    poses = []
    for pose in room.poses:
        gl = opencv_pose_to_opengl(pose)
        poses.append([*Rotation.from_matrix(gl[:3, :3]).as_quat(), *gl[:3, 3]])
    metadata = {"w": W, "h": H, "dw": w, "dh": h, "fps": 60, "K": K_rgb.T.reshape(-1).tolist(),
                "poses": poses, "cameraType": 1}
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("metadata", json.dumps(metadata))
        for i in range(room.num_views):
            ok, jpg = cv2.imencode(".jpg", scaled_color(room, i, color_scale)[..., ::-1], JPEG)
            archive.writestr(f"rgbd/{i}.jpg", jpg.tobytes())
            archive.writestr(f"rgbd/{i}.depth", lzfse.compress(room.depth[i].astype(np.float32).tobytes()))
    return path


# ------------------------------------------------------------------ plain layout


def write_plain(room: Room, folder: Path, *, depth_scale: float = 1000.0) -> Path:
    """odinseg's plain layout (docs/formats.md#plain-layout): intrinsics.txt, color/<name>.png,
    depth/<name>.png (uint16, depth_scale per metre), pose/<name>.txt (4x4 camera-to-world)."""
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / "intrinsics.txt", room.K)
    for i in range(room.num_views):
        write_png(folder / "color" / f"frame_{i}.png", room.rgb[i])
        write_png(folder / "depth" / f"frame_{i}.png", depth_units(room.depth[i], depth_scale))
        (folder / "pose").mkdir(exist_ok=True)
        np.savetxt(folder / "pose" / f"frame_{i}.txt", room.poses[i])
    return folder


def write_redwood(room: Room, folder: Path, *, intrinsic_json: bool = True,
                  trajectory: str = "trajectory.log") -> Path:
    """Open3D's / Redwood's layout as Open3D writes it: color/%05d.png, depth/%05d.png (uint16
    mm), a .log trajectory (per frame a line "i i i+1", then the 4x4 camera-to-world row by
    row; Open3D's WritePinholeCameraTrajectoryToLOG writes the inverse of its extrinsic) and
    camera_intrinsic.json as o3d.io.write_pinhole_camera_intrinsic does (Eigen's column-major
    order of intrinsic_matrix)."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(room.num_views):
        write_png(folder / "color" / f"{i:05d}.png", room.rgb[i])
        write_png(folder / "depth" / f"{i:05d}.png", depth_units(room.depth[i], 1000.0))
        entries.append(f"{i} {i} {i + 1}\n" + "\n".join(" ".join(f"{x:.17g}" for x in row) for row in room.poses[i]))
    (folder / trajectory).write_text("\n".join(entries) + "\n")
    if intrinsic_json:
        height, width = room.depth.shape[1:]
        (folder / "camera_intrinsic.json").write_text(json.dumps(
            {"width": width, "height": height, "intrinsic_matrix": room.K.T.reshape(-1).tolist()}))
    return folder


def room_colour(points: np.ndarray) -> np.ndarray:
    """A smooth colour pattern over world points [...,3] of the box room."""
    return np.stack([60 + 40 * points[..., 0], 40 + 50 * points[..., 1], 50 + 60 * points[..., 2]], -1)


def cast_room(pose: np.ndarray, K: np.ndarray, hw) -> np.ndarray:
    """World points [H,W,3] a camera (OpenCV c2w ``pose``, K) sees on the inside of ROOM."""
    from test_geometry_sensor_cloud import ROOM

    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ pose[:3, :3].T
    eye = pose[:3, 3]
    bound = np.where(rays > 0, ROOM[1], ROOM[0])
    with np.errstate(divide="ignore"):
        t = np.where(np.abs(rays) > 1e-12, (bound - eye) / rays, np.inf).min(-1)
    return eye + t[..., None] * rays


def write_plain_unregistered(room: Room, folder: Path, K_color: np.ndarray, color_hw, color_from_depth: np.ndarray
                             ) -> Path:
    """The plain layout with colour from a second camera (docs/formats.md#plain-layout: color_intrinsics.txt, and
    depth_to_color.txt taking depth-camera points to colour-camera points): the colour images
    are rendered from that camera, painting :func:`room_colour` on the walls."""
    write_plain(room, folder)
    np.savetxt(folder / "color_intrinsics.txt", K_color)
    np.savetxt(folder / "depth_to_color.txt", color_from_depth)
    for i in range(room.num_views):
        color_pose = room.poses[i] @ np.linalg.inv(color_from_depth)
        points = cast_room(color_pose, K_color, color_hw)
        write_png(folder / "color" / f"frame_{i}.png", np.round(room_colour(points)).clip(0, 255).astype(np.uint8))
    return folder


# ------------------------------------------------------------------ ROS bags


def write_rosbag(room: Room, path: Path, *, ros: int, color_times, depth_times, pose_times, poses_at,
                 topics: dict[str, str], depth_encoding: str = "16UC1", empty_pose_topic: bool = False,
                 color_camera=None, depth_units_m: float | None = None) -> Path:
    """A bag as the RealSense ROS wrapper records it (sensor_msgs/Image rgb8 colour, 16UC1 mm or
    32FC1 m depth, sensor_msgs/CameraInfo with row-major K, header stamps) plus a
    geometry_msgs/PoseStamped trajectory of the colour optical frame (REP 103), written with
    rosbags' writers and typestores (ROS 1 .bag or ROS 2 sqlite3 folder). ``color_camera`` =
    (K_color, (h, w), color_from_depth): colour from a second camera (unaligned depth topic),
    rendered on the room with :func:`room_colour`; the pose topic then holds its poses.
    ``depth_units_m``: depth stored in these units, announced as a RealSense SDK recording does
    (std_msgs/Float32 on ``/device_0/sensor_0/option/Depth Units/value``)."""
    from rosbags.typesys import Stores, get_typestore

    if ros == 1:
        from rosbags.rosbag1 import Writer

        store, writer, serialize = get_typestore(Stores.ROS1_NOETIC), Writer(path), "serialize_ros1"
    else:
        from rosbags.rosbag2 import Writer

        store, writer, serialize = get_typestore(Stores.ROS2_HUMBLE), Writer(path, version=9), "serialize_cdr"
    types = store.types
    header_fields = types["std_msgs/msg/Header"].__dataclass_fields__

    def header(t: float, frame: str):
        stamp = types["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        extra = {"seq": 0} if "seq" in header_fields else {}
        return types["std_msgs/msg/Header"](**extra, stamp=stamp, frame_id=frame)

    h, w = room.depth.shape[1:]

    def info(t: float, K=room.K, hw=(h, w)):
        fields = types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        kw = {"d": np.zeros(5), "k": K.reshape(-1), "r": np.eye(3).reshape(-1),
              "p": np.hstack([K, np.zeros((3, 1))]).reshape(-1)}
        if "D" in fields:  # ROS 1 field names
            kw = {key.upper(): value for key, value in kw.items()}
        return types["sensor_msgs/msg/CameraInfo"](header=header(t, "camera_color_optical_frame"), height=hw[0],
                                                   width=hw[1],
                                                   distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                   **kw)

    def image(t: float, array: np.ndarray, encoding: str):
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        return types["sensor_msgs/msg/Image"](header=header(t, "camera_color_optical_frame"), height=array.shape[0],
                                              width=array.shape[1], encoding=encoding, is_bigendian=0,
                                              step=data.size // array.shape[0], data=data)

    depth_to_color_pose = np.eye(4) if color_camera is None else np.linalg.inv(color_camera[2])

    def point(xyz):
        return types["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))

    with writer as bag:
        conns = {name: bag.add_connection(topic, msgtype, typestore=store) for name, (topic, msgtype) in {
            "color": (topics["color"], "sensor_msgs/msg/Image"),
            "color_info": (topics["color_info"], "sensor_msgs/msg/CameraInfo"),
            "depth": (topics["depth"], "sensor_msgs/msg/Image"),
            "depth_info": (topics["depth_info"], "sensor_msgs/msg/CameraInfo"),
            "pose": (topics["pose"], "geometry_msgs/msg/PoseStamped")}.items()}
        if depth_units_m is not None:
            conns["units"] = bag.add_connection("/device_0/sensor_0/option/Depth Units/value",
                                                "std_msgs/msg/Float32", typestore=store)

        def put(name: str, t: float, message, msgtype: str):
            bag.write(conns[name], int(round(t * 1e9)), getattr(store, serialize)(message, msgtype))

        if depth_units_m is not None:
            put("units", color_times[0], types["std_msgs/msg/Float32"](data=depth_units_m), "std_msgs/msg/Float32")
        per_metre = 1000.0 if depth_units_m is None else 1.0 / depth_units_m
        for i, (tc, td) in enumerate(zip(color_times, depth_times)):
            if color_camera is None:
                put("color", tc, image(tc, room.rgb[i], "rgb8"), "sensor_msgs/msg/Image")
                put("color_info", tc, info(tc), "sensor_msgs/msg/CameraInfo")
            else:
                K_color, hw_color, _ = color_camera
                seen = cast_room(room.poses[i] @ depth_to_color_pose, K_color, hw_color)
                rgb = np.round(room_colour(seen)).clip(0, 255).astype(np.uint8)
                put("color", tc, image(tc, rgb, "rgb8"), "sensor_msgs/msg/Image")
                put("color_info", tc, info(tc, K_color, hw_color), "sensor_msgs/msg/CameraInfo")
            depth = (depth_units(room.depth[i], per_metre) if depth_encoding == "16UC1"
                     else room.depth[i].astype(np.float32))
            put("depth", td, image(td, depth, depth_encoding), "sensor_msgs/msg/Image")
            put("depth_info", td, info(td), "sensor_msgs/msg/CameraInfo")
        if not empty_pose_topic:
            for t in pose_times:
                pose = poses_at(t) @ depth_to_color_pose
                q = Rotation.from_matrix(pose[:3, :3]).as_quat()
                orientation = types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
                message = types["geometry_msgs/msg/PoseStamped"](
                    header=header(t, "map"), pose=types["geometry_msgs/msg/Pose"](position=point(pose[:3, 3]),
                                                                                    orientation=orientation))
                put("pose", t, message, "geometry_msgs/msg/PoseStamped")
    return path


# ------------------------------------------------------------------ scenes in time (TUM, bags)


def tum_capture(room: Room, folder: Path, *, depth_offset: float = 0.007, gt_rate_hz: float = 100.0):
    """A TUM sequence of the room: colour at 30 Hz-ish stamps, depth ``depth_offset`` later,
    ground truth at ``gt_rate_hz`` never on a colour stamp, following a constant-velocity
    motion through each view's pose (so slerp + linear interpolation is exact there)."""
    color_times = 1305031102.175304 + np.arange(room.num_views) * 0.0333
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])

    def poses_at(t):
        i = int(np.argmin(np.abs(color_times - t)))
        motion = np.eye(4)
        motion[:3, :3] = Rotation.from_rotvec(axis * 0.6 * (t - color_times[i])).as_matrix()
        motion[:3, 3] = np.array([0.2, 0.05, -0.1]) * (t - color_times[i])
        return room.poses[i] @ motion

    pose_times = [t + dt for t in color_times for dt in (-0.4 / gt_rate_hz, 0.6 / gt_rate_hz)]
    return write_tum(room, folder, color_times=color_times, depth_times=color_times + depth_offset,
                        pose_times=pose_times, poses_at=poses_at)


REALSENSE = {"color": "/camera/color/image_raw", "color_info": "/camera/color/camera_info",
             "depth": "/camera/aligned_depth_to_color/image_raw",
             "depth_info": "/camera/aligned_depth_to_color/camera_info", "pose": "/slam/camera_pose"}


def ros_capture(room: Room, path: Path, *, ros: int, depth_offset: float = 0.003, **kwargs) -> Path:
    color_times = 1700000000.25 + np.arange(room.num_views) * 0.1
    axis = np.array([0.2, 0.9, -0.3]) / np.linalg.norm([0.2, 0.9, -0.3])

    def poses_at(t):
        i = int(np.argmin(np.abs(color_times - t)))
        motion = np.eye(4)
        motion[:3, :3] = Rotation.from_rotvec(axis * 0.8 * (t - color_times[i])).as_matrix()
        motion[:3, 3] = np.array([0.1, -0.2, 0.3]) * (t - color_times[i])
        return room.poses[i] @ motion

    pose_times = [t + dt for t in color_times for dt in (-0.004, 0.006)]
    return write_rosbag(room, path, ros=ros, color_times=color_times, depth_times=color_times + depth_offset,
                           pose_times=pose_times, poses_at=poses_at, **{"topics": REALSENSE, **kwargs})


# ------------------------------------------------------------------ committed fixtures

FIXTURE_ROOM = {"num_views": 2, "hw": (6, 8), "seed": 0}


def write_fixtures(root: Path) -> dict[str, Path]:
    """One few-kilobyte capture per format of the same 2-view 6x8 room, under ``root``
    (``python tests/capture_writers.py tests/fixtures/captures`` rewrites them)."""
    room = make_room(**FIXTURE_ROOM)
    root.mkdir(parents=True, exist_ok=True)
    paths = {
        "plain": write_plain(room, root / "plain"),
        "nerfstudio": write_nerfstudio(room, root / "nerfstudio"),
        "tum": tum_capture(room, root / "rgbd_dataset_freiburg3_fixture"),
        "replica": write_replica(room, root / "replica" / "room0"),
        "arkitscenes": write_arkitscenes(room, root / "41069025"),
        "scannetpp": write_scannetpp_iphone(room, root / "02455b3d20"),
        "record3d": write_r3d(room, root / "fixture.r3d", color_scale=2),
        "rosbag": ros_capture(room, root / "realsense.bag", ros=1),
    }
    return paths


if __name__ == "__main__":
    import shutil

    target = Path(sys.argv[1])
    shutil.rmtree(target, ignore_errors=True)
    for name, written in write_fixtures(target).items():
        files = [written] if written.is_file() else [f for f in written.rglob("*") if f.is_file()]
        print(f"{name}: {sum(f.stat().st_size for f in files)} bytes")
