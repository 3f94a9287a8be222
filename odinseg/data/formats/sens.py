"""ScanNet's raw SensorData ``.sens`` file (:mod:`odinseg.data.sens`; depth units from its
header's ``depth_shift``, so ``depth_scale`` does not apply): the frames of
:func:`odinseg.data.sens.iter_sens_views` (what :func:`odinseg.data.sens.read_sens` stacks),
colour brought to the depth size, K the depth camera's."""

from __future__ import annotations

from pathlib import Path

from odinseg.data.formats import register
from odinseg.data.formats.common import FrameStream, ReadOptions, set_images


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() == ".sens"


@register("sens", detect=detect, description="ScanNet .sens file")
def read(path: Path, options: ReadOptions) -> FrameStream:
    from odinseg.data.sens import iter_sens_views, read_sens_header, sens_depth_intrinsics

    K = sens_depth_intrinsics(read_sens_header(path))

    def loaded():
        for view in iter_sens_views(path, frame_stride=options.frame_stride, max_frames=options.max_frames):
            set_images(view, color=view["color"], depth=view["depth"], K=K)
            yield view

    return FrameStream(loaded(), source=path, scene_id=path.stem)
