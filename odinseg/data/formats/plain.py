"""The plain layout: the least a custom RGB-D recording needs (odinseg's own)::

    my_capture/
      intrinsics.txt        3x3 (or 4x4) pinhole K of the depth images, pixel centres at
                            integers (OpenCV): fx 0 cx / 0 fy cy / 0 0 1
      color/<name>.jpg|png  colour frames (one size; resized to the depth size when the colour
                            shows the depth camera's view, i.e. the same aspect ratio)
      depth/<name>.png      16-bit depth, ``depth_scale`` units per metre (default 1000 = mm),
                            0 = no reading; also 16-bit .pgm, .tif/.tiff, or .ppm/.pnm with
                            three equal channels (same units); or depth/<name>.npy / float
                            .tiff, float32 metres (or ``depth_scale`` units when given)
      pose/<name>.txt       4x4 camera-to-world of the depth camera (x right, y down, z forward)
      color_intrinsics.txt  optional: K of the colour images when colour comes from another
                            camera than depth (RealSense, Kinect without registration)
      depth_to_color.txt    optional: 4x4 taking depth-camera points to colour-camera points
                            (default identity)

Frames are matched by file name (``<name>``) and taken in natural order (2 < 10). With
``color_intrinsics.txt`` the colour is sampled at the depth pixels
(:func:`odinseg.geometry.cameras.color_at_depth_pixels`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    ASPECT_TOLERANCE,
    COLOR_SUFFIXES,
    FrameStream,
    ReadOptions,
    check_depth_scale,
    check_rigid,
    frame_stream,
    natural_key,
    read_color,
    read_depth_file,
    set_images,
    views_to_load,
)
from odinseg.errors import InputError
from odinseg.geometry.cameras import color_at_depth_pixels

DEPTH_SUFFIXES = (".png", ".pgm", ".ppm", ".pnm", ".npy", ".tif", ".tiff", ".exr")  # .exr: refused with its fix


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "intrinsics.txt").is_file()


def _files_by_stem(directory: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    if not directory.is_dir():
        raise InputError(f"{directory}: folder not found (a plain scene folder needs color/, depth/, "
                         "pose/ and intrinsics.txt)")
    files: dict[str, Path] = {}
    for path in sorted(directory.iterdir()):
        if path.suffix.lower() in suffixes:
            if path.stem in files:
                raise InputError(f"{directory}: frame {path.stem!r} appears twice "
                                 f"({files[path.stem].name}, {path.name})")
            files[path.stem] = path
    return files


def _check_pairs(folder: Path, colors: dict, depths: dict, poses: dict) -> None:
    """Every frame needs a colour, a depth and a pose file: name the unmatched ones."""
    if not colors:
        raise InputError(f"{folder / 'color'}: no colour frames (expected color/<name>.jpg or .png)")
    for name in sorted(colors, key=natural_key):
        if name not in depths:
            raise InputError(f"{colors[name]}: no depth/{name}.png, .pgm, .ppm, .tiff or .npy (3D mode needs "
                             "depth for every colour frame; for single images use --mode 2d)")
        if name not in poses:
            raise InputError(f"{colors[name]}: no pose/{name}.txt (4x4 camera-to-world)")
    extra = sorted(set(depths) - set(colors), key=natural_key)
    if extra:
        shown = ", ".join(depths[name].name for name in extra[:5])
        raise InputError(f"{folder / 'depth'}: {len(depths)} depth frames but {len(colors)} colour frames; "
                         f"no color/<name> for {shown}{' ...' if len(extra) > 5 else ''}")


@register("plain", detect=detect,
          description="plain layout (folder with intrinsics.txt color/ depth/ pose/)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    """Read a plain folder (module docstring). ``frame_ids`` are the frame names when all are
    integers, else positions 0..V-1 in natural order."""
    from odinseg.data.scannet import read_intrinsics_file, read_matrix

    folder = path
    depth_scale = options.depth_scale  # None: images.read_depth_image's default per file type
    K_depth = read_intrinsics_file(folder / "intrinsics.txt")
    if options.intrinsics is not None:
        K_depth = options.intrinsics_matrix()
    K_color = None
    if (folder / "color_intrinsics.txt").is_file():
        K_color = read_intrinsics_file(folder / "color_intrinsics.txt")
    color_from_depth = np.eye(4)
    if (folder / "depth_to_color.txt").is_file():
        color_from_depth = check_rigid(read_matrix(folder / "depth_to_color.txt"),
                                       str(folder / "depth_to_color.txt"))
        if K_color is None:
            raise InputError(f"{folder / 'depth_to_color.txt'}: given without color_intrinsics.txt "
                             "(the colour camera's K is needed to sample it)")
    colors = _files_by_stem(folder / "color", COLOR_SUFFIXES)
    depths = _files_by_stem(folder / "depth", DEPTH_SUFFIXES)
    poses = _files_by_stem(folder / "pose", (".txt",))
    _check_pairs(folder, colors, depths, poses)
    names = sorted(colors, key=natural_key)[:: options.frame_stride]
    numeric = all(name.isdigit() for name in names)
    pose_of = {name: check_rigid(read_matrix(poses[name]), str(poses[name])) for name in names}
    views = [{"pose": pose_of[name], "frame_id": int(name) if numeric else i, "name": str(colors[name]),
              "frame_name": name} for i, name in enumerate(names)]

    def loaded():
        first_color = first_depth = None
        for view in views_to_load(views, options):
            name = view["frame_name"]
            depth = read_depth_file(depths[name], depth_scale)
            color = read_color(colors[name])
            if first_depth is None:
                check_depth_scale(depth, depths[name], depth_scale)
                first_color, first_depth = (colors[name], color.shape[:2]), (depths[name], depth.shape)
            for (first, hw), (file, shape) in ((first_color, (colors[name], color.shape[:2])),
                                              (first_depth, (depths[name], depth.shape))):
                if tuple(shape) != tuple(hw):
                    raise InputError(f"{file}: size {shape[1]}x{shape[0]} differs from {first.name}'s "
                                     f"{hw[1]}x{hw[0]} (all frames of a folder must share one size)")
            if K_color is not None:
                color, depth = color_at_depth_pixels(color, depth, K_depth, K_color, color_from_depth)
            elif color.shape[:2] != depth.shape:
                ratio = (color.shape[1] / color.shape[0]) / (depth.shape[1] / depth.shape[0])
                if abs(ratio - 1.0) > ASPECT_TOLERANCE:
                    raise InputError(f"{colors[name]}: colour {color.shape[1]}x{color.shape[0]} and depth "
                                     f"{depth.shape[1]}x{depth.shape[0]} have different aspect ratios; give the "
                                     "colour camera's K in color_intrinsics.txt (and depth_to_color.txt)")
            set_images(view, color=color, depth=depth, K=K_depth)
            yield view

    return frame_stream(views, loaded(), source=folder / "pose", scene_id=folder.name)
