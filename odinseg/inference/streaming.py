"""A growing 3D instance map from an RGB-D stream, with instance ids that persist (robots, phones,
long scans).

    stream = StreamingSegmenter()                 # the shipped model; or StreamingSegmenter(segmenter, config)
    for rgb, depth, K, pose in camera:
        status = stream.add_frame(rgb, depth, K, pose)   # "keyframe", "frame" or why it was skipped
    objects = stream.instances()                  # SceneInstances on the map; .instance_ids persist

How it works. Each accepted frame goes through keyframe selection
(:mod:`odinseg.inference.keyframes`: pose distance, then view overlap with what is already
mapped); only keyframes are kept. A keyframe's pixels are pooled into the map's 2 cm voxels
(the same sensor cloud as :func:`odinseg.geometry.sensor_cloud.sensor_cloud`; map points keep
their index as the map grows). After every ``update_every`` new keyframes the model runs once
on the last ``window`` keyframes, predicting on the map points those keyframes see. The
window's instances are matched to the map's instances of the same class by 3D mask IoU on
those points that the map instance has observed before (Hungarian, scipy ``linear_sum_assignment``, accepted above ``match_iou``): a
matched map instance keeps its id and its mask becomes the per-point majority vote of every
window it was matched in; an unmatched window instance scoring at least ``new_score`` gets a
new id. A map instance's score is the sum of its matched scores divided by the number of
windows that matched it or saw at least half of it and missed it (so objects found
consistently keep their score, flickering ones fade). Semantic labels are the argmax of the summed per-class scores.

Memory: the keyframes in the window (at most ``window`` views), the map's voxel sums, the
coarse coverage set and per-instance vote counters ([K,M] uint8 each; a row that reaches 254
observations is halved, rounding up) — all bounded by the scanned area, not the frame count:
once the room is covered no frame becomes a keyframe and nothing grows.

Bad input, per frame (the returned status names it and ``skipped`` counts it):

- ``"repeated"`` / ``"out_of_order"``: a ``frame_id`` equal to / below the last accepted one;
- ``"no_depth"``: depth None or without any valid reading;
- ``"lost_tracking"``: a pose with NaN or inf (the tracker lost itself; one warning, then
  counted), as the file readers skip such frames;
- ``"pose_jump"``: the camera moved more than ``max_jump`` metres since the last accepted
  frame (a tracking glitch). When ``jump_patience`` consecutive frames all jump, each within
  ``max_jump`` of the previous, the tracker has relocalised: that frame is accepted (counted
  in ``relocalisations``) and the stream continues from there.

A frame whose size differs from the stream's, or a non-rigid pose or bad intrinsics, raises a
one-line :class:`odinseg.errors.InputError` (a programming error, not a sensor glitch).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections import Counter, deque
from dataclasses import dataclass, field

import torch

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.geometry.normals import nonzero_normals
from odinseg.geometry.sensor_cloud import view_voxel_sums
from odinseg.inference.api import Segmenter
from odinseg.inference.keyframes import KeyframeConfig, KeyframeSelector, pack_keys, pose_distance
from odinseg.inference.results import SceneInstances

KEYFRAME = "keyframe"
FRAME = "frame"
SKIP_REASONS = ("repeated", "out_of_order", "no_depth", "lost_tracking", "pose_jump")
_VOTE_LIMIT = 254  # uint8 counters are halved when a row reaches this


@dataclass
class StreamingConfig:
    """Streaming options (module docstring). window: keyframes per model pass; update_every:
    a pass after this many new keyframes (<= window); match_iou: least 3D IoU for a window
    instance to continue a map instance; new_score: least score for a window instance to
    start a new map instance (weaker ones only update matches); min_points: window instances
    with fewer target points are ignored; max_jump / jump_patience: pose-jump handling."""

    window: int = 8
    update_every: int = 2
    match_iou: float = 0.25
    new_score: float = 0.1
    min_points: int = 20
    max_jump: float = 1.0
    jump_patience: int = 3
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)


@dataclass
class _Keyframe:
    view: Scene  # one validated view
    points: torch.Tensor  # [N] int64 map points this keyframe sees
    frame_id: int


class _PointMap:
    """The map's 2 cm voxels: per-voxel sums (xyz, rgb, normal, count; see
    sensor_cloud.view_voxel_sums) in insertion order, so a point's index never changes."""

    def __init__(self, voxel_size: float) -> None:
        self.voxel_size = float(voxel_size)
        self.keys = torch.zeros(0, dtype=torch.int64)
        self.sums = torch.zeros(0, 10, dtype=torch.float64)
        self._sorted = self.keys
        self._order = self.keys

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def insert(self, rows: torch.Tensor) -> torch.Tensor:
        """Add voxel sums rows [N,10]; returns the map index [N] int64 of each row's voxel."""
        means = rows[:, :3] / rows[:, 9:]  # inside its voxel: its key is the voxel's key
        keys = pack_keys(torch.round(means / self.voxel_size))
        position = torch.searchsorted(self._sorted, keys).clamp_max(max(len(self) - 1, 0))
        found = (self._sorted[position] == keys) if len(self) else torch.zeros_like(keys, dtype=torch.bool)
        index = torch.empty_like(keys)
        index[found] = self._order[position[found]]
        new_keys, inverse = torch.unique(keys[~found], return_inverse=True)
        index[~found] = len(self) + inverse
        self.keys = torch.cat([self.keys, new_keys])
        self.sums = torch.cat([self.sums, self.sums.new_zeros(new_keys.shape[0], 10)])
        self.sums.index_add_(0, index, rows)
        self._sorted, self._order = torch.sort(self.keys)
        return index

    def points(self, index: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(points [L,3] float32, colors [L,3] uint8, normals [L,3] float32) of map points
        ``index`` (None = all)."""
        total = self.sums if index is None else self.sums[index]
        count = total[:, 9:]
        points = (total[:, :3] / count).to(torch.float32)
        colors = (total[:, 3:6] / count).round().clamp(0, 255).to(torch.uint8)
        normals = nonzero_normals(torch.nn.functional.normalize(total[:, 6:9], dim=-1))
        return points, colors, normals.to(torch.float32)


def _grow_columns(counter: torch.Tensor, width: int) -> torch.Tensor:
    if counter.shape[1] >= width:
        return counter
    return torch.cat([counter, counter.new_zeros(counter.shape[0], width - counter.shape[1])], 1)


def match_instances(window_masks: torch.Tensor, window_classes: torch.Tensor,
                    map_masks: torch.Tensor, map_classes: torch.Tensor, min_iou: float,
                    observed: torch.Tensor | None = None) -> list[tuple[int, int]]:
    """Hungarian matching of window instances to map instances on the same points.

    window_masks [A,L] bool, window_classes [A], map_masks [B,L] bool, map_classes [B];
    observed [B,L] bool (None = all): the points each map instance has been observed on
    (map_masks within them). The IoU of a pair counts only the points the map instance has
    observed, so the part of an object first seen in this window does not count against it.
    Maximises the summed IoU over pairs of one class; returns the (window row, map row)
    pairs whose IoU exceeds ``min_iou``, by window row.
    """
    from scipy.optimize import linear_sum_assignment

    if window_masks.shape[0] == 0 or map_masks.shape[0] == 0:
        return []
    a = window_masks.to(torch.float32)
    b = map_masks.to(torch.float32)
    inter = (a @ b.T).to(torch.float64)  # exact: counts below 2**24
    window_size = a.sum(1, dtype=torch.float64)[:, None] if observed is None else \
        (a @ observed.to(torch.float32).T).to(torch.float64)
    union = window_size + b.sum(1, dtype=torch.float64)[None] - inter
    iou = torch.where(union > 0, inter / union.clamp_min(1), torch.zeros_like(inter))
    iou[window_classes[:, None] != map_classes[None, :]] = 0.0
    rows, cols = linear_sum_assignment(iou.numpy(), maximize=True)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if iou[r, c] > min_iou]


class StreamingSegmenter:
    """A persistent 3D instance map over an RGB-D stream, in world coordinates (module
    docstring). ``segmenter``: any :class:`Segmenter` (None loads the shipped model)."""

    def __init__(self, segmenter: Segmenter | None = None, config: StreamingConfig | None = None,
                 *, window: int | None = None, scene_id: str = "stream") -> None:
        config = config or StreamingConfig()
        if window is not None:  # shorthand for config.window (passes at most every window)
            config = dataclasses.replace(config, window=int(window),
                                         update_every=max(1, min(config.update_every, int(window))))
        if config.window < 1 or not 1 <= config.update_every <= config.window:
            raise InputError(f"window / update_every: expected window >= 1 and 1 <= update_every <= window, "
                             f"got {config.window} / {config.update_every}")
        if segmenter is None:
            from odinseg.inference.api import load_model

            segmenter = load_model()
        self.segmenter = segmenter
        self.config = config
        self.scene_id = scene_id
        self.reset()

    def reset(self) -> None:
        """Forget every frame, the map and its instances (ids start again at 1)."""
        self.selector = KeyframeSelector(self.config.keyframes)
        self.map = _PointMap(self.segmenter.config.voxel_size)
        self._window: deque[_Keyframe] = deque(maxlen=self.config.window)
        self._pending = 0
        self._size: tuple[int, int] | None = None
        self._last_id: int | None = None
        self._last_pose: torch.Tensor | None = None
        self._jumps: list[torch.Tensor] = []
        self.skipped: Counter[str] = Counter()
        self.relocalisations = 0
        self.num_frames = 0  # accepted frames
        self.num_keyframes = 0
        self.num_updates = 0  # model passes
        self._ids = torch.zeros(0, dtype=torch.int64)
        self._classes = torch.zeros(0, dtype=torch.int64)  # model class index
        self._score_sum = torch.zeros(0, dtype=torch.float64)
        self._observations = torch.zeros(0, dtype=torch.int64)  # matched + missed windows
        self._votes = torch.zeros(0, 0, dtype=torch.uint8)  # [K,M] windows that put the point in
        self._seen = torch.zeros(0, 0, dtype=torch.uint8)  # [K,M] matched windows that saw the point
        self._semantic = torch.zeros(len(self.segmenter.classes), 0, dtype=torch.float32)  # [C,M]
        self._next_instance = 1
        self._cached: SceneInstances | None = None

    # ------------------------------------------------------------------ frames

    @property
    def frame_ids(self) -> list[int]:
        """Frame ids of the keyframes in the current window."""
        return [k.frame_id for k in self._window]

    def add_frame(self, rgb, depth, intrinsics, cam_to_world, frame_id: int | None = None) -> str:
        """Add one frame: rgb [3,H,W] uint8, depth [H,W] metres (0 = no reading; None = none),
        intrinsics [3,3], cam_to_world [4,4] (torch or numpy); frame_id: its number in the
        stream (default: one more than the last). Returns ``"keyframe"``, ``"frame"`` (accepted,
        not kept) or the skip reason (module docstring)."""
        if frame_id is not None and self._last_id is not None:
            if int(frame_id) == self._last_id:
                return self._skip("repeated")
            if int(frame_id) < self._last_id:
                return self._skip("out_of_order")
        if depth is None:
            return self._skip("no_depth")
        if not bool(torch.isfinite(torch.as_tensor(cam_to_world)).all()):
            if not self.skipped["lost_tracking"]:  # one warning; the rest are counted in skipped
                warnings.warn("stream: skipping a frame with a non-finite pose (lost tracking); further "
                              "ones are counted in stream.skipped['lost_tracking']", stacklevel=2)
            return self._skip("lost_tracking")

        def batched(x):
            return torch.as_tensor(x)[None]

        view = Scene(rgb=batched(rgb), depth=batched(depth), intrinsics=batched(intrinsics),
                     cam_to_world=batched(cam_to_world))
        if self._size is not None and (view.height, view.width) != self._size:
            raise InputError(f"rgb: frame size {view.width}x{view.height} differs from the stream's "
                             f"{self._size[1]}x{self._size[0]}")
        if not bool((view.depth > 0).any()):
            return self._skip("no_depth")
        pose = view.cam_to_world[0]
        if self._last_pose is not None and pose_distance(self._last_pose, pose)[0] > self.config.max_jump:
            if self._jumps and pose_distance(self._jumps[-1], pose)[0] > self.config.max_jump:
                self._jumps = []
            self._jumps.append(pose)
            if len(self._jumps) < self.config.jump_patience:
                return self._skip("pose_jump")
            self.relocalisations += 1
        self._jumps = []
        self._size = (view.height, view.width)
        self._last_id = (self._last_id + 1 if self._last_id is not None else 0) if frame_id is None \
            else int(frame_id)
        self._last_pose = pose
        self.num_frames += 1
        if not self.selector.consider(view.depth[0], view.intrinsics[0], pose):
            return FRAME
        rows = view_voxel_sums(view.depth, view.intrinsics, view.cam_to_world, view.rgb,
                               self.map.voxel_size)
        self._window.append(_Keyframe(view=view, points=torch.unique(self.map.insert(rows)),
                                      frame_id=self._last_id))
        self.num_keyframes += 1
        self._pending += 1
        self._cached = None
        if self._pending >= self.config.update_every:
            self.update()
        return KEYFRAME

    def _skip(self, reason: str) -> str:
        self.skipped[reason] += 1
        return reason

    # ------------------------------------------------------------------ the map

    def window_scene(self) -> Scene:
        """The window's keyframes as a Scene whose target points are the map points they see."""
        if not self._window:
            raise InputError("stream: no keyframe yet (call add_frame with frames that have depth)")
        local = torch.unique(torch.cat([k.points for k in self._window]))
        points, colors, normals = self.map.points(local)
        views = [k.view for k in self._window]
        return Scene(rgb=torch.cat([v.rgb for v in views]), depth=torch.cat([v.depth for v in views]),
                     intrinsics=torch.cat([v.intrinsics for v in views]),
                     cam_to_world=torch.cat([v.cam_to_world for v in views]), points=points,
                     colors=colors, normals=normals, frame_ids=self.frame_ids, scene_id=self.scene_id)

    def update(self) -> None:
        """Run the model on the window now and merge its instances into the map."""
        if not self._window:
            return
        local = torch.unique(torch.cat([k.points for k in self._window]))  # [L]
        scene = self.window_scene()
        segmenter = self.segmenter
        masks, classes, scores, semantic = segmenter._run_pass(
            segmenter._model_views(segmenter.prepare_targets(scene)))
        self._pending = 0
        self.num_updates += 1
        self._cached = None
        width = len(self.map)
        self._votes = _grow_columns(self._votes, width)
        self._seen = _grow_columns(self._seen, width)
        self._semantic = _grow_columns(self._semantic, width)
        self._semantic[:, local] += semantic.to(torch.float32)
        keep = masks.sum(1) >= self.config.min_points
        masks, classes, scores = masks[keep], classes[keep], scores[keep].to(torch.float64)
        seen = self._seen[:, local]
        current = self._votes[:, local].to(torch.int16) * 2 > seen.to(torch.int16)
        pairs = match_instances(masks, classes, current, self._classes, self.config.match_iou,
                                observed=seen > 0)
        matched_window = {a for a, _ in pairs}
        matched_map = {b for _, b in pairs}
        for a, b in pairs:
            self._votes[b, local] += masks[a].to(torch.uint8)
            self._seen[b, local] += 1
            self._score_sum[b] += scores[a]
            self._observations[b] += 1
        # a map instance this window saw (at least half of its points) but did not find
        size = current.sum(1)
        whole = (self._votes.to(torch.int16) * 2 > self._seen.to(torch.int16)).sum(1)
        missed = [b for b in range(self._ids.shape[0])
                  if b not in matched_map and whole[b] > 0 and 2 * size[b] >= whole[b]]
        self._observations[missed] += 1
        new = [a for a in range(masks.shape[0]) if a not in matched_window
               and scores[a] >= self.config.new_score]
        if new:
            count = len(new)
            votes = torch.zeros(count, width, dtype=torch.uint8)
            votes[:, local] = masks[new].to(torch.uint8)
            seen = torch.zeros(count, width, dtype=torch.uint8)
            seen[:, local] = 1
            self._votes = torch.cat([self._votes, votes])
            self._seen = torch.cat([self._seen, seen])
            self._ids = torch.cat([self._ids, torch.arange(self._next_instance, self._next_instance + count)])
            self._next_instance += count
            self._classes = torch.cat([self._classes, classes[new]])
            self._score_sum = torch.cat([self._score_sum, scores[new]])
            self._observations = torch.cat([self._observations, torch.ones(count, dtype=torch.int64)])
        full = torch.nonzero(self._seen.amax(1) >= _VOTE_LIMIT).flatten() if width else []
        for b in full:
            self._votes[b] = (self._votes[b] + 1) // 2
            self._seen[b] = (self._seen[b] + 1) // 2

    def instances(self) -> SceneInstances:
        """The map's instances on every map point, descending score, ``instance_ids`` the
        persistent ids (runs the model first on keyframes not yet in a pass; cached until the
        next keyframe)."""
        if self._pending:
            self.update()
        if self._cached is not None:
            return self._cached
        if len(self.map) == 0:
            raise InputError("stream: no keyframe yet (call add_frame with frames that have depth)")
        width = len(self.map)
        votes = _grow_columns(self._votes, width).to(torch.int16)
        masks = votes * 2 > _grow_columns(self._seen, width).to(torch.int16)
        scores = (self._score_sum / self._observations.clamp_min(1)).to(torch.float32)
        present = masks.any(1)
        order = torch.nonzero(present).flatten()
        order = order[torch.argsort(-scores[order], stable=True)]
        semantic = _grow_columns(self._semantic, width)
        points, colors, _ = self.map.points()
        segmenter = self.segmenter
        self._cached = SceneInstances(
            points=points, masks=masks[order], label_ids=segmenter._label_ids(self._classes[order]),
            scores=scores[order], semantic=segmenter._label_ids(semantic.argmax(0)),
            classes=segmenter.classes, colors=colors, frame_ids=None, scene_id=self.scene_id,
            instance_ids=self._ids[order].clone())
        return self._cached

    def state_bytes(self) -> int:
        """Bytes of tensors this stream holds (keyframes, map, coverage, instances)."""
        tensors = [self.map.keys, self.map.sums, self.map._sorted, self.map._order, self.selector.covered,
                   self._ids, self._classes, self._score_sum, self._observations, self._votes,
                   self._seen, self._semantic]
        for keyframe in self._window:
            tensors += [keyframe.points, keyframe.view.rgb, keyframe.view.depth]
        return sum(t.numel() * t.element_size() for t in tensors)


def stream_scene(scene: Scene, segmenter: Segmenter | None = None, config: StreamingConfig | None = None,
                 *, progress: bool = False) -> tuple[SceneInstances, StreamingSegmenter]:
    """Feed a scene's views to a :class:`StreamingSegmenter` in order (its ``frame_ids``) and
    return (the final map's instances, the stream). For long scans: memory follows the
    scanned area, not the number of views."""
    from tqdm import tqdm

    stream = StreamingSegmenter(segmenter, config, scene_id=scene.scene_id or "stream")
    frame_ids = scene.frame_ids or list(range(scene.num_views))
    for v in tqdm(range(scene.num_views), desc="streaming", unit="frame", disable=not progress):
        stream.add_frame(scene.rgb[v], scene.depth[v], scene.intrinsics[v], scene.cam_to_world[v],
                         frame_id=frame_ids[v])
    return stream.instances(), stream


def summarize_stream(stream: StreamingSegmenter) -> str:
    """One line: frames, keyframes, passes, map size and the skip counts."""
    skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(stream.skipped.items())) or "none"
    return (f"{stream.num_frames} frames accepted, {stream.num_keyframes} keyframes, "
            f"{stream.num_updates} model passes, {len(stream.map)} map points, "
            f"{int(stream._ids.shape[0])} map instances; skipped: {skipped}")


__all__ = ["StreamingSegmenter", "StreamingConfig", "KeyframeConfig", "match_instances", "stream_scene",
           "summarize_stream", "SKIP_REASONS"]
