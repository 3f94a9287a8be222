"""The ScanNet export layout (``intrinsic/`` with ``color/ depth/ pose/``): docs/design.md#data-on-disk
and :func:`odinseg.data.scannet.read_scannet_scene`; its mesh, when present, gives the
target points (``load_mesh``)."""

from __future__ import annotations

from pathlib import Path

from odinseg.data.formats import register
from odinseg.data.formats.common import ReadOptions, check_depth_scale, natural_key, read_depth_png
from odinseg.data.scene import Scene

DEFAULT_DEPTH_SCALE = 1000.0


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "intrinsic").is_dir()


@register("scannet", detect=detect, description="ScanNet layout (folder with intrinsic/ color/ depth/ pose/)")
def read(path: Path, options: ReadOptions) -> Scene:
    from odinseg.data.scannet import read_scannet_scene

    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    depth_files = sorted((path / "depth").glob("*.png"), key=lambda p: natural_key(p.stem))
    if depth_files:
        check_depth_scale(read_depth_png(depth_files[0], depth_scale), depth_files[0], depth_scale)
    return read_scannet_scene(path, frame_stride=options.frame_stride, max_frames=options.max_frames,
                              load_labels=False, load_mesh=options.load_mesh, depth_scale=depth_scale)
