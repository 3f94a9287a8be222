"""ROS 1 ``.bag`` (also RealSense SDK recordings) and ROS 2 bag folders, read with ``rosbags``.

``rosbags`` (pure Python; ``pip install odinseg[rosbag]``; docs ernestum.gitlab.io/rosbags)
opens both through ``rosbags.highlevel.AnyReader``. Topics are chosen with options, with
defaults for the RealSense ROS wrapper (``realsense2_camera``: ``<ns>/color/image_raw``,
``<ns>/aligned_depth_to_color/image_raw`` else ``<ns>/depth/image_rect_raw``, their
``camera_info`` beside them) and the RealSense SDK's own ``.bag`` (``/device_0/sensor_*/
Color_0|Depth_0/image/data`` and ``info/camera_info``):

- color_topic: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or
  ``sensor_msgs/CompressedImage``; color_info_topic: its ``sensor_msgs/CameraInfo`` (row-major
  ``K``; ``plumb_bob`` distortion ``D = k1 k2 t1 t2 k3`` is undone). Default: the image
  topic's ``.../camera_info`` beside it. The colour K comes from ``--intrinsics`` when given
  (no distortion), else that topic, else -- a bag with only the depth camera's camera_info --
  the depth_info_topic (aligned depth shares colour's K); with none of them the bag is
  refused, naming both options,
- depth_topic: ``sensor_msgs/Image`` 16UC1 / mono16 (``depth_scale`` per metre, 1000 for
  RealSense's default millimetre units; an SDK recording's ``.../option/Depth Units/value``
  topic, metres per unit, sets it when ``depth_scale`` is not given) or 32FC1 metres;
  depth_info_topic: its CameraInfo,
- pose_topic: ``geometry_msgs/PoseStamped``, ``geometry_msgs/TransformStamped`` or
  ``nav_msgs/Odometry`` of the colour camera in the world; default: the bag's only topic of
  one of those types. ``pose_frame="optical"`` (default) means the pose is of the colour
  camera's optical frame (REP 103 ``*_optical_frame``: x right, y down, z forward);
  ``"body"``: of a REP 103 body frame at the camera (x forward, y left, z up), converted,
- depth_to_color: the 4x4 taking depth-camera points to colour-camera points, needed when the
  depth topic is not registered to colour (its CameraInfo differs); colour is then sampled
  at the depth pixels (:func:`odinseg.geometry.cameras.color_at_depth_pixels`).

Defaults: color_topic / depth_topic are the first present of ``COLOR_SUFFIXES`` /
``DEPTH_SUFFIXES`` (topic-name endings), pose_topic the bag's only pose-typed topic,
pose_frame ``"optical"``, max_sync_ms 20. Messages are synchronised by header stamp (not the
bag's receive time): depth to colour as TUM's ``associate.py`` (within
``max_sync_ms``, 20 ms), poses interpolated to the colour stamps (slerp, rows at most 0.1 s
apart), quaternions xyzw (ROS order).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_depth_scale,
    frame_stream,
    read_color,
    set_images,
    views_to_load,
)
from odinseg.data.formats.nerfstudio import undistort_image
from odinseg.data.formats.tum import associate, interpolate_poses
from odinseg.errors import InputError
from odinseg.geometry.cameras import color_at_depth_pixels, quaternion_to_matrix

DEFAULT_DEPTH_SCALE = 1000.0
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")
# Topic-name endings of the RealSense ROS wrapper and SDK recordings, most preferred first.
COLOR_SUFFIXES = ("/color/image_raw", "/color/image_raw/compressed", "Color_0/image/data")
DEPTH_SUFFIXES = ("/aligned_depth_to_color/image_raw", "/depth/image_rect_raw", "Depth_0/image/data")
# REP 103 body axes (x forward, y left, z up) -> optical axes (x right, y down, z forward).
BODY_TO_OPTICAL = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
EXTRA_OPTIONS = ("color_topic", "depth_topic", "color_info_topic", "depth_info_topic", "pose_topic",
                 "pose_frame", "depth_to_color", "max_sync_ms")


def detect(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".bag"
    return path.is_dir() and (path / "metadata.yaml").is_file() and \
        (any(path.glob("*.db3")) or any(path.glob("*.mcap")))


def _open(path: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError(f"{path}: reading ROS bags needs rosbags; pip install rosbags "
                         "(or odinseg[rosbag])") from None
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as error:  # rosbags raises its own error types for unreadable bags
        raise InputError(f"{path}: unreadable ROS bag ({type(error).__name__}: {error})") from None
    return reader


def _pick(path: Path, topics: dict[str, object], given: str | None, suffixes: tuple[str, ...], what: str,
          option: str) -> str:
    if given is not None:
        if given not in topics:
            raise InputError(f"{path}: no topic {given} ({option}); the bag has {', '.join(sorted(topics))}")
        return given
    for suffix in suffixes:
        found = sorted(topic for topic in topics if topic.endswith(suffix))
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            raise InputError(f"{path}: several {what} topics ({', '.join(found)}); choose one with {option}")
    raise InputError(f"{path}: no {what} topic (looked for names ending in {', '.join(suffixes)}); "
                     f"name it with {option}")


def _info_topic(image_topic: str) -> str:
    for ending, info in (("/image_raw/compressed", "/camera_info"), ("/image_rect_raw", "/camera_info"),
                         ("/image_raw", "/camera_info"), ("/image/data", "/info/camera_info")):
        if image_topic.endswith(ending):
            return image_topic[: -len(ending)] + info
    return image_topic.rsplit("/", 1)[0] + "/camera_info"


def _stamp(message) -> float:
    stamp = message.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _pose_matrix(message, msgtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(translation [3], quaternion xyzw [4]) of a pose message."""
    if msgtype.endswith("TransformStamped"):
        t, q = message.transform.translation, message.transform.rotation
    elif msgtype.endswith("Odometry"):
        t, q = message.pose.pose.position, message.pose.pose.orientation
    else:
        t, q = message.pose.position, message.pose.orientation
    return np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w])


def _camera_info(reader, connection, path: Path) -> tuple[np.ndarray, tuple[int, int], np.ndarray, str]:
    for conn, _, raw in reader.messages(connections=[connection]):
        info = reader.deserialize(raw, conn.msgtype)
        # ROS 1 spells the fields K and D, ROS 2 k and d
        K = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=np.float64).reshape(3, 3)
        D = info.d if hasattr(info, "d") else info.D
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"{path} {connection.topic}: CameraInfo K has no focal length (uncalibrated camera)")
        return K, (int(info.height), int(info.width)), np.asarray(D, dtype=np.float64), \
            str(info.distortion_model)
    raise InputError(f"{path} {connection.topic}: camera_info topic has no messages")


def _sdk_depth_units(reader, connections: dict, path: Path) -> float | None:
    """Depth units per metre from a RealSense SDK recording's "Depth Units" option, if any."""
    topics = [t for t in connections if t.endswith("/option/Depth Units/value")]
    if not topics:
        return None
    for conn, _, raw in reader.messages(connections=[connections[topics[0]]]):
        metres = float(reader.deserialize(raw, conn.msgtype).data)
        if not metres > 0:
            raise InputError(f"{path} {topics[0]}: depth units {metres} m (expected > 0)")
        return 1.0 / metres
    return None


def _decode_color(message, msgtype: str, source: str) -> np.ndarray:
    if msgtype.endswith("CompressedImage"):
        suffix = ".png" if "png" in str(message.format).lower() else ".jpg"
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / f"frame{suffix}"
            file.write_bytes(bytes(message.data))
            try:
                return read_color(file)
            except InputError as error:
                raise InputError(f"{source}: {str(error).split(': ', 1)[-1]}") from None
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    encoding = str(message.encoding).lower()
    if encoding not in channels:
        raise InputError(f"{source}: colour encoding {message.encoding!r} (expected one of {', '.join(channels)})")
    h, w, c = int(message.height), int(message.width), channels[encoding]
    rows = np.asarray(message.data, dtype=np.uint8).reshape(h, int(message.step))[:, : w * c]
    image = rows.reshape(h, w, c)
    if encoding == "mono8":
        return np.repeat(image, 3, 2)
    image = image[..., :3]
    return np.ascontiguousarray(image[..., ::-1] if encoding.startswith("bgr") else image)


def _decode_depth(message, source: str, depth_scale: float) -> np.ndarray:
    encoding = str(message.encoding).upper()
    h, w = int(message.height), int(message.width)
    data = np.asarray(message.data, dtype=np.uint8)
    big = bool(message.is_bigendian)
    if encoding in ("16UC1", "MONO16"):
        values = data.view(">u2" if big else "<u2").reshape(h, int(message.step) // 2)[:, :w]
        return (values / np.float32(depth_scale)).astype(np.float32)
    if encoding == "32FC1":
        values = data.view(">f4" if big else "<f4").reshape(h, int(message.step) // 4)[:, :w]
        return np.where(np.isfinite(values), values, 0.0).astype(np.float32)
    raise InputError(f"{source}: depth encoding {message.encoding!r} (expected 16UC1, mono16 or 32FC1)")


@register("rosbag", detect=detect, description="ROS 1 .bag / ROS 2 bag folder (RealSense topics by default)",
          extra_options=EXTRA_OPTIONS)
def read(path: Path, options: ReadOptions, *, color_topic: str | None = None, depth_topic: str | None = None,
         color_info_topic: str | None = None, depth_info_topic: str | None = None, pose_topic: str | None = None,
         pose_frame: str = "optical", depth_to_color=None, max_sync_ms: float = 20.0) -> FrameStream:
    if pose_frame not in ("optical", "body"):
        raise InputError(f"pose_frame: expected 'optical' or 'body', got {pose_frame!r}")
    reader = _open(path)
    try:
        return _read(reader, path, options, color_topic, depth_topic, color_info_topic, depth_info_topic,
                     pose_topic, pose_frame, depth_to_color, float(max_sync_ms) / 1000.0)
    finally:
        reader.close()


def _read(reader, path, options, color_topic, depth_topic, color_info_topic, depth_info_topic, pose_topic,
          pose_frame, depth_to_color, max_sync) -> FrameStream:
    connections = {conn.topic: conn for conn in reader.connections}
    color_topic = _pick(path, connections, color_topic, COLOR_SUFFIXES, "colour image", "color_topic")
    depth_topic = _pick(path, connections, depth_topic, DEPTH_SUFFIXES, "depth image", "depth_topic")
    color_info_topic = color_info_topic or _info_topic(color_topic)
    depth_info_topic = depth_info_topic or _info_topic(depth_topic)
    if pose_topic is None:
        candidates = sorted(t for t, c in connections.items() if c.msgtype in POSE_TYPES)
        if len(candidates) != 1:
            raise InputError(f"{path}: {'several' if candidates else 'no'} pose topics "
                             f"({', '.join(candidates) or 'PoseStamped / TransformStamped / Odometry'}); "
                             "name the colour camera's with pose_topic")
        pose_topic = candidates[0]
    for topic, option in ((pose_topic, "pose_topic"),):
        if topic not in connections:
            raise InputError(f"{path}: no topic {topic} ({option})")
    if connections[pose_topic].msgtype not in POSE_TYPES:
        raise InputError(f"{path} {pose_topic}: {connections[pose_topic].msgtype} is not a pose "
                         f"(expected {', '.join(POSE_TYPES)})")
    depth_scale = options.scale(_sdk_depth_units(reader, connections, path) or DEFAULT_DEPTH_SCALE)

    # colour K: --intrinsics, else the colour camera_info, else the depth camera_info (a bag
    # that records only the aligned depth's camera_info: aligned depth shares colour's K)
    have_color_info, have_depth_info = color_info_topic in connections, depth_info_topic in connections
    depth_info = _camera_info(reader, connections[depth_info_topic], path) if have_depth_info else None
    model = "plumb_bob"
    if options.intrinsics is not None:
        K_color, color_hw, distortion = options.intrinsics_matrix(), None, np.zeros(0)
    elif have_color_info:
        K_color, color_hw, distortion, model = _camera_info(reader, connections[color_info_topic], path)
    elif depth_info is not None and depth_to_color is None:
        K_color, color_hw, distortion, model = depth_info
        color_info_topic = depth_info_topic
    else:
        raise InputError(f"{path}: no topic {color_info_topic} (color_info_topic)"
                         + ("" if have_depth_info else f" and no {depth_info_topic} (depth_info_topic)")
                         + "; name the colour camera_info topic with --reader-option color_info_topic=..., "
                         "or give the colour camera's intrinsics with --intrinsics fx,fy,cx,cy")
    # --intrinsics is the K of the depth-registered colour images (ReadOptions): it stands for
    # both cameras unless depth_to_color says depth is another camera
    registered = depth_info is None or color_info_topic == depth_info_topic or \
        (options.intrinsics is not None and depth_to_color is None)
    K_depth = K_color
    if not registered:
        K_depth, depth_hw = depth_info[0], depth_info[1]
        registered = (color_hw is None or depth_hw == color_hw) and np.allclose(K_depth, K_color, atol=1e-6)
    color_from_depth = None
    if not registered:
        if depth_to_color is None:
            raise InputError(f"{path} {depth_topic}: depth is another camera than colour ({depth_info_topic} "
                             f"differs from {color_info_topic}); pass depth_to_color (4x4, depth -> colour "
                             "camera) or record the aligned depth topic")
        color_from_depth = np.asarray(depth_to_color, dtype=np.float64).reshape(4, 4)

    # pass 1: stamps and poses
    stamps: dict[str, list[float]] = {color_topic: [], depth_topic: []}
    for conn, _, raw in reader.messages(connections=[connections[color_topic], connections[depth_topic]]):
        stamps[conn.topic].append(_stamp(reader.deserialize(raw, conn.msgtype)))
    pose_rows = []
    pose_conn = connections[pose_topic]
    for conn, _, raw in reader.messages(connections=[pose_conn]):
        message = reader.deserialize(raw, conn.msgtype)
        pose_rows.append((_stamp(message), *_pose_matrix(message, conn.msgtype)))
    for topic in (color_topic, depth_topic):
        if not stamps[topic]:
            raise InputError(f"{path} {topic}: topic has no messages")
    if not pose_rows:
        raise InputError(f"{path} {pose_topic}: pose topic has no messages")
    color_times, depth_times = np.array(stamps[color_topic]), np.array(stamps[depth_topic])
    pairs = associate(color_times, depth_times, max_sync)
    if not pairs:
        raise InputError(f"{path} {color_topic}: no colour stamp within {max_sync * 1000:g} ms of a {depth_topic} "
                         f"stamp (colour {color_times.min():.3f}-{color_times.max():.3f} s, depth "
                         f"{depth_times.min():.3f}-{depth_times.max():.3f} s)")
    pose_rows.sort(key=lambda row: row[0])
    pose_times = np.array([row[0] for row in pose_rows])
    quaternions = np.stack([row[2] for row in pose_rows])
    quaternion_to_matrix(quaternions, source=f"{path} {pose_topic}")  # refuses non-unit ones
    times = color_times[[i for i, _ in pairs]]
    poses = interpolate_poses(times, pose_times, np.stack([row[1] for row in pose_rows]), quaternions)
    if not np.isfinite(poses).all((1, 2)).any():
        raise InputError(f"{path} {pose_topic}: no pose within 0.1 s around any synchronised frame (poses "
                         f"{pose_times.min():.3f}-{pose_times.max():.3f} s, frames {times.min():.3f}-{times.max():.3f} s)")
    if pose_frame == "body":
        poses = poses @ BODY_TO_OPTICAL
    if color_from_depth is not None:
        poses = poses @ color_from_depth  # the depth camera's pose: c2w_colour @ colour_from_depth
    views = [{"pose": poses[k], "frame_id": k, "name": f"{path} {color_topic} message {i}", "pair": (i, j)}
             for k, (i, j) in enumerate(pairs)][:: options.frame_stride]

    # pass 2 (as the stream is read, on its own handle): decode the kept frames, each yielded
    # once its colour and depth messages have both arrived
    topics = (color_topic, depth_topic)

    def loaded():
        wanted = {view["pair"][0]: view for view in views_to_load(views, options)}
        wanted_depth = {view["pair"][1]: view for view in wanted.values()}
        order = iter(wanted.values())
        upcoming = next(order, None)
        counters = {color_topic: 0, depth_topic: 0}
        number = 0
        bag = _open(path)
        try:
            chosen = [conn for conn in bag.connections if conn.topic in topics]
            for conn, _, raw in bag.messages(connections=chosen):
                index = counters[conn.topic]
                counters[conn.topic] += 1
                table = wanted if conn.topic == color_topic else wanted_depth
                if index not in table:
                    continue
                message = bag.deserialize(raw, conn.msgtype)
                source = f"{path} {conn.topic} message {index}"
                if conn.topic == color_topic:
                    table[index]["color"] = _decode_color(message, conn.msgtype, source)
                else:
                    table[index]["depth"] = _decode_depth(message, source, depth_scale)
                while upcoming is not None and "color" in upcoming and "depth" in upcoming:
                    yield _finish(upcoming, number)
                    number += 1
                    upcoming = next(order, None)
            if upcoming is not None:
                raise InputError(f"{upcoming['name']}: its {'depth' if 'color' in upcoming else 'colour'} message "
                                 "is missing from the bag")
        finally:
            bag.close()

    def _finish(view, number):
        color, depth = view["color"], view["depth"]
        if number == 0:
            check_depth_scale(depth, view["name"], depth_scale)
        if distortion.size and np.abs(distortion).max() > 0:
            if model not in ("plumb_bob", "rational_polynomial") or distortion.size < 5:
                raise InputError(f"{path} {color_info_topic}: distortion model {model!r} is not supported "
                                 "(plumb_bob k1 k2 t1 t2 k3)")
            coefficients = dict(zip(("k1", "k2", "p1", "p2", "k3"), distortion[:5].tolist()), k4=0.0)
            color, _ = undistort_image(color, K_color, coefficients, "OPENCV", nearest=False)
        if color_from_depth is not None:
            color, depth = color_at_depth_pixels(color, depth, K_depth, K_color, color_from_depth)
        elif tuple(depth.shape) != tuple(color.shape[:2]):
            raise InputError(f"{path} {depth_topic}: depth {depth.shape[1]}x{depth.shape[0]} but colour "
                             f"{color.shape[1]}x{color.shape[0]} with the same CameraInfo")
        set_images(view, color=color, depth=depth, K=K_depth)
        return view

    return frame_stream(views, loaded(), source=f"{path} {pose_topic}", scene_id=path.stem)
