"""Camera and world conventions as explicit transforms (computed in numpy float64).

Every function returns the type it was given: numpy arrays (or lists) in -> numpy float64
out; torch tensors in -> torch tensors out, on the first tensor's device, floating results in
its floating dtype (float32 in -> float32 out; the arithmetic is float64 either way).
Tensors that need grad are refused (these are data conversions, not differentiable ops).

odinseg's :class:`odinseg.data.Scene` is OpenCV camera-to-world in metres: camera x right,
y down, z forward (the direction of view); pixel (u, v) has its centre at integer
coordinates in K. Capture formats differ on every one of these, and a wrong one gives a
silently wrong scene, so each reader converts with the functions here:

- camera axes: OpenGL / ARKit / nerfstudio / Blender cameras are x right, y up, z backward
  (they look along -z); :func:`opengl_to_opencv` flips y and z of the camera frame,
- pose direction: camera-to-world (c2w) vs world-to-camera (w2c, "extrinsics", COLMAP,
  ARKitScenes' ``.traj``): :func:`invert_rigid`,
- quaternion order: xyzw (ROS, TUM, scipy, Record3D) vs wxyz (COLMAP, Eigen's constructor):
  :func:`quaternion_xyzw_to_wxyz`, :func:`quaternion_to_matrix`,
- world up axis: z-up (ScanNet, what ScanNet-trained weights assume) vs y-up (ARKit,
  OpenGL scenes): :func:`y_up_to_z_up`.
"""

from __future__ import annotations

import functools

import numpy as np

from odinseg.errors import InputError

__all__ = [
    "OPENGL_TO_OPENCV",
    "Y_UP_TO_Z_UP",
    "axis_angle_to_matrix",
    "invert_rigid",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "pose_from_translation_quaternion",
    "quaternion_to_matrix",
    "quaternion_xyzw_to_wxyz",
    "quaternion_wxyz_to_xyzw",
    "rotation_between",
    "slerp",
    "y_up_to_z_up",
]

# Camera-frame change between OpenGL (x right, y up, z back) and OpenCV (x right, y down,
# z forward); its own inverse.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
# World change y-up -> z-up: (x, y, z) -> (x, -z, y), a proper rotation of +90 deg about x.
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
# Quaternions whose norm is further than this from 1 are refused, not silently normalised.
QUATERNION_NORM_TOLERANCE = 1e-3


def _is_tensor(value) -> bool:
    return type(value).__module__.split(".", 1)[0] == "torch" and hasattr(value, "detach")


def _same_type(function):
    """Run ``function`` on numpy; when any argument is a torch tensor, give tensors back."""
    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        tensors = [a for a in (*args, *kwargs.values()) if _is_tensor(a)]
        if not tensors:
            return function(*args, **kwargs)
        import torch

        for tensor in tensors:
            if tensor.requires_grad:
                raise InputError(f"{function.__name__}: got a tensor that requires grad; these "
                                 "conversions are not differentiable (pass tensor.detach())")
        first = tensors[0]
        float_dtype = first.dtype if first.dtype.is_floating_point else torch.float64

        def to_numpy(value):
            return value.detach().cpu().numpy() if _is_tensor(value) else value

        def to_torch(value):
            if isinstance(value, tuple):
                return tuple(to_torch(v) for v in value)
            if isinstance(value, np.ndarray):
                tensor = torch.from_numpy(np.ascontiguousarray(value))
                if tensor.dtype.is_floating_point:
                    tensor = tensor.to(float_dtype)
                return tensor.to(first.device)
            return value

        result = function(*(to_numpy(a) for a in args), **{k: to_numpy(v) for k, v in kwargs.items()})
        return to_torch(result)

    return wrapper


@_same_type
def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world [...,4,4] -> OpenCV camera-to-world (same camera, same world).

    A point p_cv = (x, y, z) in the OpenCV camera frame is (x, -y, -z) in the OpenGL one, so
    c2w_cv = c2w_gl @ diag(1, -1, -1, 1): the camera's y and z columns change sign.
    """
    return np.asarray(c2w, dtype=np.float64) @ OPENGL_TO_OPENCV


@_same_type
def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world [...,4,4] -> OpenGL camera-to-world (the inverse of the above)."""
    return np.asarray(c2w, dtype=np.float64) @ OPENGL_TO_OPENCV


@_same_type
def invert_rigid(T: np.ndarray) -> np.ndarray:
    """[R | t] [...,4,4] -> [R^T | -R^T t]: c2w <-> w2c, exact for rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    rotation_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -(rotation_t @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


@_same_type
def quaternion_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """[...,4] (x, y, z, w) -> (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


@_same_type
def quaternion_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """[...,4] (w, x, y, z) -> (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


@_same_type
def quaternion_to_matrix(q: np.ndarray, *, order: str = "xyzw", source: str = "quaternion",
                         tolerance: float = QUATERNION_NORM_TOLERANCE) -> np.ndarray:
    """Unit quaternions [...,4] in ``order`` ("xyzw" or "wxyz") -> rotations [...,3,3].

    Hamilton convention, active rotation (R v = q v q*). A quaternion whose norm is not 1
    within ``tolerance`` raises InputError naming ``source`` (a writer that drops precision is
    fine; a column-order mix-up is not); within it, q is normalised.
    """
    if order not in ("xyzw", "wxyz"):
        raise InputError(f"order: expected 'xyzw' or 'wxyz', got {order!r}")
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise InputError(f"{source}: expected quaternions [...,4], got shape {list(q.shape)}")
    if order == "wxyz":
        q = quaternion_wxyz_to_xyzw(q)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = np.flatnonzero(~np.isfinite(norm) | (np.abs(norm - 1.0) > tolerance))
    if bad.size:
        first = int(bad[0])
        raise InputError(f"{source}: quaternion {first} has norm {float(norm.reshape(-1)[first]):.6g} "
                         f"(expected a unit quaternion {order}, within {tolerance:g})")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@_same_type
def pose_from_translation_quaternion(t: np.ndarray, q: np.ndarray, *, order: str = "xyzw",
                                     source: str = "pose") -> np.ndarray:
    """Translations [...,3] and quaternions [...,4] -> [...,4,4] transforms [R(q) | t]."""
    t = np.asarray(t, dtype=np.float64)
    rotation = quaternion_to_matrix(q, order=order, source=source)
    T = np.zeros((*rotation.shape[:-2], 4, 4))
    T[..., :3, :3] = rotation
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


@_same_type
def axis_angle_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vectors [...,3] (axis * angle, radians) -> rotations [...,3,3] (Rodrigues)."""
    r = np.asarray(r, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1)[..., None, None]
    axis = r / np.where(angle[..., 0] > 0, angle[..., 0], 1.0)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    cross = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                      np.stack([-y, x, zero], -1)], -2)
    eye = np.broadcast_to(np.eye(3), cross.shape)
    return eye + np.sin(angle) * cross + (1 - np.cos(angle)) * (cross @ cross)


@_same_type
def y_up_to_z_up(T: np.ndarray) -> np.ndarray:
    """A pose or point transform [...,4,4] in a y-up world -> the same in a z-up world."""
    return Y_UP_TO_Z_UP @ np.asarray(T, dtype=np.float64)


@_same_type
def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation [3,3] taking direction a [3] onto direction b [3]."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(a @ b)
    if sine < 1e-12:
        if cosine > 0:
            return np.eye(3)
        # opposite: half a turn about any axis perpendicular to a
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        perpendicular = np.cross(a, helper)
        return axis_angle_to_matrix(np.pi * perpendicular / np.linalg.norm(perpendicular))
    return axis_angle_to_matrix(axis / sine * np.arctan2(sine, cosine))


@_same_type
def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions q0, q1 [N,4] (any one order) at
    fractions s [N] in [0, 1]; takes the short way (q and -q are the same rotation)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-9
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1 - s, np.sin((1 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@_same_type
def color_at_depth_pixels(color: np.ndarray, depth: np.ndarray, depth_intrinsics: np.ndarray,
                          color_intrinsics: np.ndarray, color_from_depth: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Register colour to an unregistered depth camera by sampling it at the depth pixels.

    color [h,w,3] uint8 of the colour camera (K ``color_intrinsics`` [3,3]); depth [H,W]
    metres of the depth camera (K ``depth_intrinsics`` [3,3]); color_from_depth [4,4] takes
    depth-camera points to colour-camera points (both OpenCV axes). Every depth pixel with a
    reading is unprojected, moved into the colour camera, projected and the colour image
    sampled there (bilinear). Returns (colour [H,W,3] uint8 at the depth pixels, depth [H,W]
    with 0 where the point falls outside the colour image or behind it, which then has no
    colour). The view keeps the depth camera's K and pose.
    """
    import cv2

    depth = np.asarray(depth, dtype=np.float64)
    height, width = depth.shape
    K_d = np.asarray(depth_intrinsics, dtype=np.float64)
    K_c = np.asarray(color_intrinsics, dtype=np.float64)
    T = np.asarray(color_from_depth, dtype=np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - K_d[0, 2] - K_d[0, 1] * (v - K_d[1, 2]) / K_d[1, 1]) / K_d[0, 0] * depth
    y = (v - K_d[1, 2]) / K_d[1, 1] * depth
    points = np.stack([x, y, depth], -1) @ T[:3, :3].T + T[:3, 3]  # [H,W,3] colour camera
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uc = (K_c[0, 0] * points[..., 0] + K_c[0, 1] * points[..., 1]) / z + K_c[0, 2]
        vc = K_c[1, 1] * points[..., 1] / z + K_c[1, 2]
    h_c, w_c = color.shape[:2]
    inside = (depth > 0) & (z > 0) & (uc >= -0.5) & (uc < w_c - 0.5) & (vc >= -0.5) & (vc < h_c - 0.5)
    map_u = np.where(inside, uc, -1.0).astype(np.float32)
    map_v = np.where(inside, vc, -1.0).astype(np.float32)
    sampled = cv2.remap(np.ascontiguousarray(color), map_u, map_v, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    sampled[~inside] = 0
    return sampled, np.where(inside, depth, 0.0).astype(np.float32)
