"""The ScanNet export layout (``intrinsic/`` with ``color/ depth/ pose/``): docs/design.md#data-on-disk
and :func:`odinseg.data.scannet.iter_scannet_views` (the frames :func:`odinseg.data.scannet.
read_scannet_scene` stacks); its mesh, when present, gives the target points (``load_mesh``)."""

from __future__ import annotations

from pathlib import Path

from odinseg.data.formats import register
from odinseg.data.formats.common import (
    FrameStream,
    ReadOptions,
    check_depth_scale,
    natural_key,
    read_depth_png,
    set_images,
)

DEFAULT_DEPTH_SCALE = 1000.0


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "intrinsic").is_dir()


@register("scannet", detect=detect, description="ScanNet layout (folder with intrinsic/ color/ depth/ pose/)")
def read(path: Path, options: ReadOptions) -> FrameStream:
    from odinseg.data.scannet import iter_scannet_views, read_scannet_points, scene_name

    depth_scale = options.scale(DEFAULT_DEPTH_SCALE)
    depth_files = sorted((path / "depth").glob("*.png"), key=lambda p: natural_key(p.stem))
    if depth_files:
        check_depth_scale(read_depth_png(depth_files[0], depth_scale), depth_files[0], depth_scale)
    views = iter_scannet_views(path, frame_stride=options.frame_stride, max_frames=options.max_frames,
                               depth_scale=depth_scale)

    def loaded():
        for view in views:
            set_images(view, color=view["color"], depth=view["depth"], K=view["K"])
            yield view

    def points() -> dict:
        return read_scannet_points(path, load_labels=False) if options.load_mesh else {}

    return FrameStream(loaded(), source=path, scene_id=scene_name(path) if options.load_mesh else path.name,
                       point_fields=points)
