"""A growing 3D instance map from an RGB-D stream, with instance ids that persist (robots, phones,
long scans).

    stream = StreamingSegmenter()                 # the shipped model; or StreamingSegmenter(segmenter, config)
    for rgb, depth, K, pose in camera:
        status = stream.add_frame(rgb, depth, K, pose)   # "keyframe", "frame" or why it was skipped
    objects = stream.instances()                  # SceneInstances on the map; .instance_ids persist

How it works. Each accepted frame goes through keyframe selection
(:mod:`odinseg.inference.keyframes`: pose distance, then view overlap with what is already
mapped); only keyframes are kept. A keyframe's pixels are pooled into the map's 2 cm voxels
(the same sensor cloud as :func:`odinseg.geometry.sensor_cloud.sensor_cloud`, less the
depth-edge pixels, :func:`odinseg.geometry.depth_edges.depth_edge_pixels`, which lie between
surfaces; map points keep their index as the map grows). After every ``update_every`` new
keyframes the model runs once on the last ``window`` keyframes, predicting on the map points
those keyframes see (their superpoints computed once, when a keyframe adds them to the map,
``keyframe_segments``). The window's instances are matched to the map's instances of the same
class by 3D mask IoU on those points that the map instance has observed before (Hungarian,
scipy ``linear_sum_assignment``, accepted above ``match_iou``): a matched map instance keeps
its id and its mask becomes the per-point majority vote of every window it was matched in;
an unmatched window instance scoring at least ``new_score`` gets a new id. A map instance's
score is the sum of its matched scores divided by the number of windows that matched it or
saw at least half of it and missed it (so objects found consistently keep their score,
flickering ones fade). Semantic labels are the argmax of the summed per-class scores.
After each pass, map instances of one class whose masks overlap with IoU above
``merge_iou`` (on the points both have observed) merge into the older one (its id stays; counters and scores add up), and map
instances whose mask fell below ``prune_points`` points or whose score fell below
``prune_score`` (seen again and again, found rarely) are dropped.

Cost and memory. Each map instance keeps sparse counters: the sorted map points it was
observed on, with a vote and an observation count (uint8) per point; a pass reads and writes
only the instances whose observed points meet the window's points (lookups and sums by one
linear merge of sorted lists, :mod:`odinseg.inference.counters`; merge IoUs per same-class
pair from the counters), so its cost follows the window, not the map. The counters equal
dense [instances x points] ones exactly (a row that reaches 254 observations is halved,
rounding up, as before). The map holds 184 bytes per 2 cm voxel (key, sorted key and order,
xyz/rgb/normal/count sums in float64, 20 semantic sums in float32; 192 with its superpoint
id), its buffers up to 1.5x that (they grow by half), plus 10 bytes per (instance, observed
point): bounded by the mapped area, not the frame count; once an area is covered no frame
there becomes a keyframe and nothing grows. After each pass the freed heap goes back to the
system (``release_memory``).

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

import ctypes
import dataclasses
import functools
import itertools
import time
import warnings
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from odinseg.data.scene import Scene
from odinseg.errors import InputError
from odinseg.geometry.depth_edges import depth_edge_pixels
from odinseg.geometry.normals import nonzero_normals
from odinseg.geometry.sensor_cloud import view_voxel_sums
from odinseg.inference.api import Segmenter
from odinseg.inference.counters import add_counters, counters_at, merge_sorted
from odinseg.inference.keyframes import KeyframeConfig, KeyframeSelector, pack_keys, pose_distance
from odinseg.inference.results import SceneInstances

if TYPE_CHECKING:
    from odinseg.data.formats import Frame

KEYFRAME = "keyframe"
FRAME = "frame"
SKIP_REASONS = ("repeated", "out_of_order", "no_depth", "lost_tracking", "pose_jump")
_VOTE_LIMIT = 254  # uint8 counters are halved when a point's observations reach this


@dataclass
class StreamingConfig:
    """Streaming options (module docstring). window: keyframes per model pass; update_every:
    a pass after this many new keyframes (<= window); match_iou: least 3D IoU for a window
    instance to continue a map instance; new_score: least score for a window instance to
    start a new map instance (weaker ones only update matches); min_points: window instances
    with fewer target points are ignored; merge_iou: map instances of one class overlapping
    above this merge (None = never); prune_points / prune_score: map instances whose mask has
    fewer points / whose score is lower are dropped (0 / None = never); edge_incidence_deg:
    depth-edge pixels (steeper than this incidence, see depth_edge_pixels) stay out of the
    map (None = keep every pixel); keyframe_segments: superpoints are computed once per
    keyframe on the map points it adds and kept (False: on all of a window's points at every
    pass, as segment_scene does); max_jump / jump_patience: pose-jump handling;
    release_memory: after each pass the heap's free pages go back to the system (glibc's
    ``malloc_trim``; nothing on other C libraries), so a pass's freed working memory does not
    stay in the process as fragments while the stream runs for hours."""

    window: int = 8
    update_every: int = 2
    match_iou: float = 0.25
    new_score: float = 0.1
    min_points: int = 20
    merge_iou: float | None = 0.5
    prune_points: int = 20
    prune_score: float | None = 0.05
    edge_incidence_deg: float | None = 80.0
    keyframe_segments: bool = True
    max_jump: float = 1.0
    jump_patience: int = 3
    release_memory: bool = True
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)


@dataclass
class FrameTimes:
    """Wall seconds of each ``add_frame`` call: count, total and longest over the whole stream,
    percentiles over the last ``RECENT`` frames (memory stays bounded on a stream of hours)."""

    RECENT = 1000
    count: int = 0
    total: float = 0.0
    longest: float = 0.0
    recent: deque = field(default_factory=lambda: deque(maxlen=FrameTimes.RECENT))

    def add(self, seconds: float) -> None:
        self.count += 1
        self.total += seconds
        self.longest = max(self.longest, seconds)
        self.recent.append(seconds)

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100) of the recent frames' seconds (0 before any frame)."""
        return float(np.percentile(np.fromiter(self.recent, float), q)) if self.recent else 0.0


@dataclass
class _Keyframe:
    view: Scene  # one validated view
    points: torch.Tensor  # [N] int64 map points this keyframe sees
    frame_id: int


class _Rows:
    """A [n, width] tensor that grows by appending zero rows (capacity grows 1.5x, so appending
    costs amortised O(new rows) and at most a third of the buffer is headroom)."""

    def __init__(self, width: int, dtype: torch.dtype) -> None:
        self._buffer = torch.zeros(0, width, dtype=dtype)
        self.length = 0

    @property
    def data(self) -> torch.Tensor:
        return self._buffer[: self.length]

    def extend(self, count: int) -> None:
        needed = self.length + count
        if needed > self._buffer.shape[0]:
            grown = torch.zeros(max(needed, 3 * self._buffer.shape[0] // 2, 1024), self._buffer.shape[1],
                                dtype=self._buffer.dtype)
            grown[: self.length] = self.data
            self._buffer = grown
        self.length = needed

    def nbytes(self) -> int:
        return self._buffer.numel() * self._buffer.element_size()


class _PointMap:
    """The map's 2 cm voxels: per-voxel sums (xyz, rgb, normal, count; see
    sensor_cloud.view_voxel_sums) in insertion order, so a point's index never changes."""

    def __init__(self, voxel_size: float) -> None:
        self.voxel_size = float(voxel_size)
        self.keys = _Rows(1, torch.int64)
        self._sums = _Rows(10, torch.float64)
        self._sorted = torch.zeros(0, dtype=torch.int64)  # the keys, ascending
        self._order = torch.zeros(0, dtype=torch.int64)  # the map index of each sorted key

    def __len__(self) -> int:
        return self.keys.length

    @property
    def sums(self) -> torch.Tensor:
        return self._sums.data

    def insert(self, rows: torch.Tensor) -> torch.Tensor:
        """Add voxel sums rows [N,10]; returns the map index [N] int64 of each row's voxel."""
        means = rows[:, :3] / rows[:, 9:]  # inside its voxel: its key is the voxel's key
        keys = pack_keys(torch.round(means / self.voxel_size))
        position = torch.searchsorted(self._sorted, keys).clamp_max(max(len(self) - 1, 0))
        found = (self._sorted[position] == keys) if len(self) else torch.zeros_like(keys, dtype=torch.bool)
        index = torch.empty_like(keys)
        index[found] = self._order[position[found]]
        new_keys, inverse = torch.unique(keys[~found], return_inverse=True)  # ascending
        start = len(self)
        index[~found] = start + inverse
        self.keys.extend(new_keys.shape[0])
        self.keys.data[start:, 0] = new_keys
        self._sums.extend(new_keys.shape[0])
        self._sums.data.index_add_(0, index, rows)
        # merge the new keys into the sorted ones: O(map) copying, no sort of the whole map
        merged, old_slots, new_slots = merge_sorted(self._sorted, new_keys)
        order = torch.empty(len(self), dtype=torch.int64)
        order[old_slots], order[new_slots] = self._order, torch.arange(start, len(self))
        self._sorted, self._order = merged, order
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

    def nbytes(self) -> int:
        return self.keys.nbytes() + self._sums.nbytes() + 8 * (self._sorted.numel() + self._order.numel())


@dataclass
class _Track:
    """One map instance: its sparse counters over the map points it was observed on (points
    ascending; votes <= seen, seen >= 1 at every listed point) and a world box of those points
    (padded by a voxel: a voxel's mean never leaves its voxel)."""

    id: int
    label: int  # model class index
    points: torch.Tensor  # [n] int64 map points, ascending
    votes: torch.Tensor  # [n] uint8 windows that put the point in the mask
    seen: torch.Tensor  # [n] uint8 matched windows that saw the point
    low: torch.Tensor  # [3] float32
    high: torch.Tensor  # [3] float32
    score_sum: float
    observations: int  # matched + missed windows

    def mask(self) -> torch.Tensor:
        """[n] bool: the majority of the windows that saw each point put it in."""
        return self.votes.to(torch.int16) * 2 > self.seen.to(torch.int16)

    def mask_points(self) -> torch.Tensor:
        return self.points[self.mask()]

    @property
    def score(self) -> float:
        return self.score_sum / max(self.observations, 1)

    def on(self, local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(votes, seen) [L] uint8 at the map points ``local`` [L] (ascending), 0 where not
        observed."""
        return counters_at(self.points, self.votes, self.seen, local)

    def add(self, local: torch.Tensor, votes: torch.Tensor, seen: torch.Tensor) -> None:
        """Add counters votes, seen [L] uint8 at the map points ``local`` [L] (ascending), then
        halve the counters if some point's observations reached the limit."""
        self.points, self.votes, self.seen = add_counters(self.points, self.votes, self.seen, local, votes, seen,
                                                          _VOTE_LIMIT)

    def grow_box(self, low: torch.Tensor, high: torch.Tensor) -> None:
        self.low, self.high = torch.minimum(self.low, low), torch.maximum(self.high, high)

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.points, self.votes, self.seen, self.low, self.high))


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim`` of this process, or None (another C library)."""
    try:
        return ctypes.CDLL(None).malloc_trim
    except (AttributeError, OSError):
        return None


def release_free_heap() -> bool:
    """Return the C heap's free pages to the system (``malloc_trim(0)``: torch tensors freed
    after a pass otherwise stay in the process as heap fragments); False where the C library
    has no malloc_trim."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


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


def _co_observed_iou(a: _Track, b: _Track, mask_a: torch.Tensor, mask_b: torch.Tensor) -> float:
    """Mask IoU of two tracks on the points both have observed, from their mask points
    ``mask_a``, ``mask_b`` (ascending): inter / (|mask_a & observed_b| + |mask_b & observed_a| -
    inter), 0 where that is 0. O(|mask| log n): no dense rows over the union."""
    votes, seen = b.on(mask_a)
    inter = int((votes.to(torch.int16) * 2 > seen.to(torch.int16)).sum())
    union = int((seen > 0).sum()) + int((a.on(mask_b)[1] > 0).sum()) - inter
    return inter / union if union > 0 else 0.0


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
        self.num_merged = 0  # map instances merged into an older one
        self.num_pruned = 0  # map instances dropped
        self._tracks: list[_Track] = []  # creation order
        self._semantic = _Rows(len(self.segmenter.classes), torch.float32)  # [M,C] summed class scores
        self._segments = _Rows(1, torch.int64)  # [M,1] superpoint of each map point (keyframe_segments)
        self._next_segment = 0
        self._next_instance = 1
        self._cached: SceneInstances | None = None
        self.frame_times = FrameTimes()

    # ------------------------------------------------------------------ frames

    @property
    def frame_ids(self) -> list[int]:
        """Frame ids of the keyframes in the current window."""
        return [k.frame_id for k in self._window]

    @property
    def num_instances(self) -> int:
        """Map instances now (merged and pruned ones gone)."""
        return len(self._tracks)

    def add_frame(self, rgb, depth, intrinsics, cam_to_world, frame_id: int | None = None) -> str:
        """Add one frame: rgb [3,H,W] uint8, depth [H,W] metres (0 = no reading; None = none),
        intrinsics [3,3], cam_to_world [4,4] (torch or numpy); frame_id: its number in the
        stream (default: one more than the last). Returns ``"keyframe"``, ``"frame"`` (accepted,
        not kept) or the skip reason (module docstring). Its wall time goes into
        ``frame_times``."""
        start = time.perf_counter()
        try:
            return self._add_frame(rgb, depth, intrinsics, cam_to_world, frame_id)
        finally:
            self.frame_times.add(time.perf_counter() - start)

    def _add_frame(self, rgb, depth, intrinsics, cam_to_world, frame_id: int | None) -> str:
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
        surface = view.depth
        if self.config.edge_incidence_deg is not None:
            edges = depth_edge_pixels(view.depth, view.intrinsics, max_incidence_deg=self.config.edge_incidence_deg)
            surface = torch.where(edges, torch.zeros_like(surface), surface)
        rows = view_voxel_sums(surface, view.intrinsics, view.cam_to_world, view.rgb, self.map.voxel_size)
        if rows.shape[0] == 0:  # every reading at a depth edge: nothing to map
            return FRAME
        self._window.append(_Keyframe(view=view, points=torch.unique(self.map.insert(rows)),
                                      frame_id=self._last_id))
        self._semantic.extend(len(self.map) - self._semantic.length)
        if self._keyframe_segments:
            self._segment_new_points()
        self.num_keyframes += 1
        self._pending += 1
        self._cached = None
        if self._pending >= self.config.update_every:
            self.update()
        return KEYFRAME

    @property
    def _keyframe_segments(self) -> bool:
        return self.config.keyframe_segments and bool(getattr(self.segmenter.config, "superpoints", False))

    def _segment_new_points(self) -> None:
        """Superpoints of the map points the last keyframe added (their ids follow the earlier
        keyframes'), kept for every later pass."""
        from odinseg.geometry import segment_points

        start = self._segments.length
        if start == len(self.map):
            return
        points, colors, normals = self.map.points(torch.arange(start, len(self.map)))
        segments = segment_points(points, normals, colors) + self._next_segment
        self._segments.extend(len(self.map) - start)
        self._segments.data[start:, 0] = segments
        self._next_segment = int(segments.max()) + 1

    def _skip(self, reason: str) -> str:
        self.skipped[reason] += 1
        return reason

    # ------------------------------------------------------------------ the map

    def _local(self) -> torch.Tensor:
        """[L] int64 ascending: the map points the window's keyframes see."""
        if not self._window:
            raise InputError("stream: no keyframe yet (call add_frame with frames that have depth)")
        return torch.unique(torch.cat([k.points for k in self._window]))

    def window_scene(self, local: torch.Tensor | None = None) -> Scene:
        """The window's keyframes as a Scene whose target points are the map points they see
        (``local``, from :meth:`_local` when None)."""
        local = self._local() if local is None else local
        points, colors, normals = self.map.points(local)
        segments = None
        if self._keyframe_segments:  # numbered 0..S-1 by their first point, as segment_points does
            segments = torch.unique(self._segments.data[local, 0], return_inverse=True)[1]
        views = [k.view for k in self._window]
        return Scene(rgb=torch.cat([v.rgb for v in views]), depth=torch.cat([v.depth for v in views]),
                     intrinsics=torch.cat([v.intrinsics for v in views]),
                     cam_to_world=torch.cat([v.cam_to_world for v in views]), points=points,
                     colors=colors, normals=normals, segments=segments, frame_ids=self.frame_ids,
                     scene_id=self.scene_id)

    def update(self) -> None:
        """Run the model on the window now and merge its instances into the map."""
        if not self._window:
            return
        local = self._local()  # [L]
        scene = self.window_scene(local)
        segmenter = self.segmenter
        masks, classes, scores, semantic = segmenter._run_pass(
            segmenter._model_views(segmenter.prepare_targets(scene)))
        self._pending = 0
        self.num_updates += 1
        self._cached = None
        self._semantic.data[local] += semantic.to(torch.float32).T
        keep = masks.sum(1) >= self.config.min_points
        masks, classes, scores = masks[keep].cpu(), classes[keep].cpu(), scores[keep].to(torch.float64).cpu()
        pad = self.map.voxel_size
        low, high = scene.points.amin(0) - pad, scene.points.amax(0) + pad  # the window's box
        # the map instances with an observed point among the window's: only they can match or miss
        nearby = [(t, *t.on(local)) for t in self._tracks
                  if bool((t.low <= high).all() and (t.high >= low).all())]
        nearby = [(t, v, s) for t, v, s in nearby if bool(s.any())]
        candidates = [t for t, _, _ in nearby]
        empty = torch.zeros(0, local.shape[0], dtype=torch.uint8)
        votes = torch.stack([v for _, v, _ in nearby]) if nearby else empty
        seen = torch.stack([s for _, _, s in nearby]) if nearby else empty
        current = votes.to(torch.int16) * 2 > seen.to(torch.int16)  # [B,L] their masks here
        pairs = match_instances(masks, classes, current, torch.tensor([t.label for t in candidates], dtype=torch.int64),
                                self.config.match_iou, observed=seen > 0)
        matched_window = {a for a, _ in pairs}
        matched_map = {b for _, b in pairs}
        ones = torch.ones(local.shape[0], dtype=torch.uint8)
        touched = set()
        for a, b in pairs:
            track = candidates[b]
            track.add(local, masks[a].to(torch.uint8), ones)
            track.grow_box(low, high)
            track.score_sum += float(scores[a])
            track.observations += 1
            touched.add(track.id)
        # a map instance this window saw (at least half of its points) but did not find
        size = current.sum(1)
        for b, track in enumerate(candidates):
            if b in matched_map:
                continue
            whole = int(track.mask().sum())
            if whole > 0 and 2 * int(size[b]) >= whole:
                track.observations += 1
                touched.add(track.id)
        for a in range(masks.shape[0]):
            if a in matched_window or scores[a] < self.config.new_score:
                continue
            self._tracks.append(_Track(id=self._next_instance, label=int(classes[a]), points=local.clone(),
                                       votes=masks[a].to(torch.uint8), seen=ones.clone(), low=low.clone(),
                                       high=high.clone(), score_sum=float(scores[a]), observations=1))
            touched.add(self._next_instance)
            self._next_instance += 1
        self._merge_and_prune([t for t in self._tracks if t.id in touched])
        if self.config.release_memory:
            release_free_heap()

    def _merge_and_prune(self, touched: list[_Track]) -> None:
        """Merge touched map instances of one class overlapping above ``merge_iou`` into the
        older one (greedily, highest IoU first), then drop touched ones too small or too weak."""
        config = self.config
        gone: set[int] = set()
        if config.merge_iou is not None and len(touched) > 1:
            pairs = []
            masks = [t.mask_points() for t in touched]
            for i, j in itertools.combinations(range(len(touched)), 2):  # one class only can merge
                if touched[i].label == touched[j].label:
                    iou = _co_observed_iou(touched[i], touched[j], masks[i], masks[j])
                    if iou > config.merge_iou:
                        pairs.append((iou, touched[i], touched[j]))
            for _, older, younger in sorted(pairs, key=lambda p: (-p[0], p[1].id, p[2].id)):
                if older.id in gone or younger.id in gone:
                    continue
                older.add(younger.points, younger.votes, younger.seen)
                older.grow_box(younger.low, younger.high)
                older.score_sum += younger.score_sum
                older.observations += younger.observations
                gone.add(younger.id)
                self.num_merged += 1
        for track in touched:
            if track.id in gone:
                continue
            if (config.prune_points and int(track.mask().sum()) < config.prune_points) or \
                    (config.prune_score is not None and track.score < config.prune_score):
                gone.add(track.id)
                self.num_pruned += 1
        if gone:
            self._tracks = [t for t in self._tracks if t.id not in gone]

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
        masks = torch.zeros(len(self._tracks), width, dtype=torch.bool)
        for k, track in enumerate(self._tracks):
            masks[k, track.mask_points()] = True
        scores = torch.tensor([t.score_sum / max(t.observations, 1) for t in self._tracks],
                              dtype=torch.float64).to(torch.float32)
        order = torch.nonzero(masks.any(1)).flatten()
        order = order[torch.argsort(-scores[order], stable=True)]
        labels = torch.tensor([t.label for t in self._tracks], dtype=torch.int64)
        ids = torch.tensor([t.id for t in self._tracks], dtype=torch.int64)
        points, colors, _ = self.map.points()
        segmenter = self.segmenter
        self._cached = SceneInstances(
            points=points, masks=masks[order], label_ids=segmenter._label_ids(labels[order]),
            scores=scores[order], semantic=segmenter._label_ids(self._semantic.data.argmax(1)),
            classes=segmenter.classes, colors=colors, frame_ids=None, scene_id=self.scene_id,
            instance_ids=ids[order])
        return self._cached

    def state_bytes(self) -> int:
        """Bytes of tensors this stream holds (keyframes, map, coverage, instances)."""
        total = self.map.nbytes() + self._semantic.nbytes() + self._segments.nbytes()
        total += sum(t.nbytes() for t in self._tracks)
        total += self.selector.covered.numel() * self.selector.covered.element_size()
        for keyframe in self._window:
            total += sum(t.numel() * t.element_size() for t in (keyframe.points, keyframe.view.rgb,
                                                                 keyframe.view.depth))
        return total


def stream_frames(frames: Iterable[Frame], segmenter: Segmenter | None = None,
                  config: StreamingConfig | None = None, *, scene_id: str = "stream",
                  progress: bool = False) -> tuple[SceneInstances, StreamingSegmenter]:
    """Feed ``frames`` to a :class:`StreamingSegmenter` as they come and return (the final
    map's instances, the stream). frames: any iterable of :class:`odinseg.data.formats.Frame`
    (``rgb [H,W,3]`` uint8, ``depth [H,W]`` metres, ``intrinsics [3,3]``, ``cam_to_world
    [4,4]``, ``frame_id``), e.g. :func:`odinseg.data.formats.iter_frames` of a capture or a
    camera's live generator. Nothing here keeps a frame: memory follows the scanned area
    (the stream's own state), not the number of frames."""
    from tqdm import tqdm

    stream = StreamingSegmenter(segmenter, config, scene_id=scene_id)
    for frame in tqdm(frames, desc="streaming", unit="frame", disable=not progress):
        stream.add_frame(np.ascontiguousarray(frame.rgb.transpose(2, 0, 1)), frame.depth, frame.intrinsics,
                         frame.cam_to_world, frame_id=frame.frame_id)
    return stream.instances(), stream


def stream_scene(scene: Scene, segmenter: Segmenter | None = None, config: StreamingConfig | None = None,
                 *, progress: bool = False) -> tuple[SceneInstances, StreamingSegmenter]:
    """:func:`stream_frames` over a scene's views in order (its ``frame_ids``). For a capture
    on disk, ``stream_frames(iter_frames(path))`` never holds the whole scan."""
    from odinseg.data.formats import Frame

    frame_ids = scene.frame_ids or list(range(scene.num_views))
    frames = (Frame(rgb=scene.rgb[v].permute(1, 2, 0).numpy(), depth=scene.depth[v].numpy(),
                    intrinsics=scene.intrinsics[v].numpy(), cam_to_world=scene.cam_to_world[v].numpy(),
                    frame_id=frame_ids[v]) for v in range(scene.num_views))
    return stream_frames(frames, segmenter, config, scene_id=scene.scene_id or "stream", progress=progress)


def summarize_stream(stream: StreamingSegmenter) -> str:
    """Two lines: frames, keyframes, passes, map size, instances and the skip counts; the time
    per frame (``add_frame``'s wall time: median and 95th percentile of the last frames,
    longest) and keyframes per second of that time."""
    skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(stream.skipped.items())) or "none"
    times = stream.frame_times
    rate = stream.num_keyframes / times.total if times.total > 0 else 0.0
    recent = f"the last {len(times.recent)}" if times.count > len(times.recent) else f"all {times.count}"
    return (f"{stream.num_frames} frames accepted, {stream.num_keyframes} keyframes, "
            f"{stream.num_updates} model passes, {len(stream.map)} map points, "
            f"{stream.num_instances} map instances ({stream.num_merged} merged, {stream.num_pruned} pruned); "
            f"skipped: {skipped}\n"
            f"time per frame: median {1000 * times.percentile(50):.0f} ms, 95th percentile "
            f"{1000 * times.percentile(95):.0f} ms ({recent} frames), longest {1000 * times.longest:.0f} ms; "
            f"{rate:.2f} keyframes per second of frame time")


__all__ = ["StreamingSegmenter", "StreamingConfig", "KeyframeConfig", "FrameTimes", "match_instances", "stream_frames",
           "stream_scene", "summarize_stream", "SKIP_REASONS"]
