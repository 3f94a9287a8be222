"""The streaming map: keyframes, persistent ids (an oracle segmenter on an analytic furnished
room), flat state once the room is covered, Hungarian matching against brute force, the map's
point cloud against the batch sensor cloud, bad frames, and one pass of a real model."""

from __future__ import annotations

import itertools
import math
import platform
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from odinseg.data.classes import scannet20
from odinseg.errors import InputError
from odinseg.evaluation import InstanceEvaluator, scannet_benchmark
from odinseg.evaluation.streaming import IdentityMetrics
from odinseg.geometry.depth_edges import depth_edge_pixels
from odinseg.geometry.sensor_cloud import sensor_cloud_reference
from odinseg.inference import streaming
from odinseg.inference.keyframes import KeyframeConfig, KeyframeSelector, pose_distance
from odinseg.inference.streaming import (
    StreamingConfig,
    StreamingSegmenter,
    match_instances,
    summarize_stream,
)

sys.path.insert(0, str(Path(__file__).parent))
import _stream_fixtures as room  # noqa: E402

HW = (60, 80)


def run_stream(num_frames, config=None, segmenter=None):
    stream = StreamingSegmenter(segmenter or room.OracleSegmenter(), config or StreamingConfig(window=6, update_every=2))
    metrics = IdentityMetrics(scannet_benchmark(), min_points=100)
    updates = 0
    for i, (rgb, depth, K, pose) in enumerate(room.frames(num_frames, HW)):
        stream.add_frame(rgb, depth, K, pose, frame_id=i)
        if stream.num_updates > updates:
            updates = stream.num_updates
            result = stream.instances()
            metrics.add(room.ground_truth(result.points.numpy()), result.masks.numpy(),
                        result.instance_ids.numpy())
    return stream, metrics


@pytest.fixture(scope="module")
def two_loops():
    return run_stream(80)


def test_oracle_map_keeps_one_id_per_object(two_loops):
    stream, metrics = two_loops
    figures = metrics.result()
    assert stream.num_updates >= 5 and figures["updates"] == stream.num_updates
    assert figures["gt_instances"] == len(room.OBJECTS)
    assert figures["id_switches"] == 0
    assert figures["fragmentation"] == 1.0
    assert figures["matched_fraction"] > 0.9
    result = stream.instances()
    assert sorted(result.instance_ids.tolist()) == list(range(1, len(room.OBJECTS) + 1))
    evaluator = InstanceEvaluator(scannet_benchmark())
    evaluator.add("room", room.ground_truth(result.points.numpy()), result.masks.numpy(),
                  result.label_ids.numpy(), result.scores.numpy())
    ap = evaluator.result()
    assert ap["all_ap_50%"] == pytest.approx(1.0) and ap["all_ap"] > 0.9
    # semantic: every point the oracle labelled carries its GT class
    gt_labels = room.ground_truth(result.points.numpy()) // 1000
    assert (result.semantic.numpy() == gt_labels).mean() == 1.0


def test_state_stops_growing_once_the_room_is_covered():
    stream = StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=6, update_every=2))
    sizes = []
    for i, (rgb, depth, K, pose) in enumerate(room.frames(120, HW)):
        stream.add_frame(rgb, depth, K, pose, frame_id=i)
        if i % 40 == 39:
            stream.instances()  # flush pending keyframes
            sizes.append((stream.num_keyframes, len(stream.map), stream.state_bytes(), stream.num_updates))
    assert stream.num_frames == 120
    assert sizes[0][0] >= 8  # the first loop makes keyframes
    assert sizes[1] == sizes[0] and sizes[2] == sizes[0]  # later loops add nothing: flat state


@pytest.mark.parametrize("edge_incidence_deg", [None, 80.0])
def test_map_cloud_equals_the_batch_sensor_cloud_of_its_keyframes(edge_incidence_deg):
    stream = StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=50, update_every=50,
                                                                        edge_incidence_deg=edge_incidence_deg))
    kept = []
    for i, frame in enumerate(room.frames(20, HW)):
        if stream.add_frame(*frame, frame_id=i) == "keyframe":
            kept.append(frame)
    depth, K, pose, rgb = (torch.from_numpy(np.stack([f[j] for f in kept])) for j in (1, 2, 3, 0))
    if edge_incidence_deg is not None:  # the map leaves out the depth-edge pixels
        edges = depth_edge_pixels(depth, K, max_incidence_deg=edge_incidence_deg)
        assert 0 < int(edges.sum()) < 0.2 * edges.numel()
        depth = torch.where(edges, torch.zeros_like(depth), depth)
    ref_points, ref_colors, _ = sensor_cloud_reference(depth, K, pose, rgb)
    points, colors, _ = stream.map.points()
    assert points.shape == ref_points.shape
    order = np.lexsort(np.round(points.numpy() / 0.02).T[::-1])
    torch.testing.assert_close(points[order], ref_points, atol=1e-5, rtol=0)
    assert (colors[order].int() - ref_colors.int()).abs().max() <= 1


class DenseReferenceStream(StreamingSegmenter):
    """The map's bookkeeping with dense [instances x map points] uint8 counters (the previous
    implementation), as the reference for the sparse counters; no merging or pruning."""

    def reset(self):
        super().reset()
        self.dense_ids = torch.zeros(0, dtype=torch.int64)
        self.dense_classes = torch.zeros(0, dtype=torch.int64)
        self.score_sum = torch.zeros(0, dtype=torch.float64)
        self.observations = torch.zeros(0, dtype=torch.int64)
        self.votes = torch.zeros(0, 0, dtype=torch.uint8)
        self.seen = torch.zeros(0, 0, dtype=torch.uint8)

    @staticmethod
    def grow(counter, width):
        return torch.cat([counter, counter.new_zeros(counter.shape[0], width - counter.shape[1])], 1)

    def update(self):
        if not self._window:
            return
        local = self._local()
        masks, classes, scores, semantic = self.segmenter._run_pass(self.window_scene(local))
        self._pending = 0
        self.num_updates += 1
        self._cached = None
        self._semantic.data[local] += semantic.to(torch.float32).T
        width = len(self.map)
        self.votes, self.seen = self.grow(self.votes, width), self.grow(self.seen, width)
        keep = masks.sum(1) >= self.config.min_points
        masks, classes, scores = masks[keep], classes[keep], scores[keep].to(torch.float64)
        seen = self.seen[:, local]
        current = self.votes[:, local].to(torch.int16) * 2 > seen.to(torch.int16)
        pairs = match_instances(masks, classes, current, self.dense_classes, self.config.match_iou,
                                observed=seen > 0)
        matched_window, matched_map = {a for a, _ in pairs}, {b for _, b in pairs}
        for a, b in pairs:
            self.votes[b, local] += masks[a].to(torch.uint8)
            self.seen[b, local] += 1
            self.score_sum[b] += scores[a]
            self.observations[b] += 1
        size = current.sum(1)
        whole = (self.votes.to(torch.int16) * 2 > self.seen.to(torch.int16)).sum(1)
        missed = [b for b in range(self.dense_ids.shape[0])
                  if b not in matched_map and whole[b] > 0 and 2 * size[b] >= whole[b]]
        self.observations[missed] += 1
        new = [a for a in range(masks.shape[0]) if a not in matched_window and scores[a] >= self.config.new_score]
        if new:
            count = len(new)
            votes = torch.zeros(count, width, dtype=torch.uint8)
            votes[:, local] = masks[new].to(torch.uint8)
            seen = torch.zeros(count, width, dtype=torch.uint8)
            seen[:, local] = 1
            self.votes, self.seen = torch.cat([self.votes, votes]), torch.cat([self.seen, seen])
            self.dense_ids = torch.cat([self.dense_ids, torch.arange(self._next_instance, self._next_instance + count)])
            self._next_instance += count
            self.dense_classes = torch.cat([self.dense_classes, classes[new]])
            self.score_sum = torch.cat([self.score_sum, scores[new]])
            self.observations = torch.cat([self.observations, torch.ones(count, dtype=torch.int64)])
        for b in torch.nonzero(self.seen.amax(1) >= streaming._VOTE_LIMIT).flatten():
            self.votes[b] = (self.votes[b] + 1) // 2
            self.seen[b] = (self.seen[b] + 1) // 2

    def instances(self):
        if self._pending:
            self.update()
        width = len(self.map)
        masks = self.grow(self.votes, width).to(torch.int16) * 2 > self.grow(self.seen, width).to(torch.int16)
        scores = (self.score_sum / self.observations.clamp_min(1)).to(torch.float32)
        order = torch.nonzero(masks.any(1)).flatten()
        order = order[torch.argsort(-scores[order], stable=True)]
        return SimpleNamespace(masks=masks[order], scores=scores[order], instance_ids=self.dense_ids[order],
                               label_ids=self.segmenter._label_ids(self.dense_classes[order]),
                               semantic=self.segmenter._label_ids(self._semantic.data.argmax(1)))


@pytest.mark.parametrize("vote_limit", [254, 4])
def test_sparse_counters_equal_the_dense_ones(monkeypatch, vote_limit):
    """Without merging and pruning the sparse per-instance counters give exactly what dense
    [instances x points] counters give, pass after pass (noisy oracle; a low vote limit makes
    the halving run)."""
    monkeypatch.setattr(streaming, "_VOTE_LIMIT", vote_limit)
    config = StreamingConfig(window=6, update_every=2, merge_iou=None, prune_points=0, prune_score=None)
    sparse = StreamingSegmenter(room.NoisyOracleSegmenter(seed=3), config)
    dense = DenseReferenceStream(room.NoisyOracleSegmenter(seed=3), config)
    compared = 0
    for i, frame in enumerate(room.frames(60, HW)):
        sparse.add_frame(*frame, frame_id=i)
        dense.add_frame(*frame, frame_id=i)
        assert sparse.num_updates == dense.num_updates
        if i % 5 == 4:
            got, expected = sparse.instances(), dense.instances()
            for name in ("masks", "scores", "instance_ids", "label_ids", "semantic"):
                assert torch.equal(getattr(got, name), getattr(expected, name)), name
            compared += 1
    assert compared == 12 and sparse.num_updates >= 10
    assert sparse.num_instances > len(room.OBJECTS)  # spurious blobs made map instances too
    if vote_limit == 4:
        assert max(int(t.seen.max()) for t in sparse._tracks) < 4  # halved


def test_track_counters_add_like_dense_rows(monkeypatch):
    """_Track.add (matching and merging) against dense uint8 rows over 200 points: sum, then
    halve (rounding up) when an observation count reaches the limit."""
    monkeypatch.setattr(streaming, "_VOTE_LIMIT", 10)
    rng = np.random.default_rng(0)

    def dense(points, votes, seen):
        row_votes, row_seen = np.zeros(200, np.int64), np.zeros(200, np.int64)
        row_votes[points.numpy()], row_seen[points.numpy()] = votes.numpy(), seen.numpy()
        return row_votes, row_seen

    for _ in range(20):
        points = torch.from_numpy(np.sort(rng.choice(200, 60, replace=False)))
        seen = torch.from_numpy(rng.integers(1, 9, 60)).to(torch.uint8)
        votes = (seen.float() * torch.from_numpy(rng.random(60))).floor().to(torch.uint8)
        track = streaming._Track(id=1, label=0, points=points, votes=votes, seen=seen, low=torch.zeros(3),
                                 high=torch.ones(3), score_sum=0.5, observations=1)
        other = torch.from_numpy(np.sort(rng.choice(200, 80, replace=False)))
        other_seen = torch.from_numpy(rng.integers(1, 4, 80)).to(torch.uint8)
        other_votes = torch.from_numpy(rng.integers(0, 2, 80)).to(torch.uint8) & other_seen
        expected_votes, expected_seen = (a + b for a, b in zip(dense(points, votes, seen),
                                                                dense(other, other_votes, other_seen)))
        if expected_seen.max() >= 10:
            expected_votes, expected_seen = (expected_votes + 1) // 2, (expected_seen + 1) // 2
        track.add(other, other_votes, other_seen)
        assert torch.equal(track.points, torch.from_numpy(np.nonzero(expected_seen)[0]))
        got_votes, got_seen = dense(track.points, track.votes, track.seen)
        np.testing.assert_array_equal(got_votes, expected_votes)
        np.testing.assert_array_equal(got_seen, expected_seen)


def test_merge_iou_on_co_observed_points_equals_sets():
    rng = np.random.default_rng(1)
    tracks = []
    for k in range(5):
        points = np.sort(rng.choice(300, int(rng.integers(1, 200)), replace=False))
        seen = rng.integers(1, 4, points.shape[0])
        votes = np.minimum(seen, rng.integers(0, 4, points.shape[0]))
        tracks.append(streaming._Track(id=k + 1, label=0, points=torch.from_numpy(points),
                                       votes=torch.from_numpy(votes).to(torch.uint8),
                                       seen=torch.from_numpy(seen).to(torch.uint8), low=torch.zeros(3),
                                       high=torch.ones(3), score_sum=0.5, observations=1))
    for a in tracks:
        for b in tracks:
            got = streaming._co_observed_iou(a, b, a.mask_points(), b.mask_points())
            mask_a, mask_b = set(a.mask_points().tolist()), set(b.mask_points().tolist())
            inter = len(mask_a & mask_b)
            union = len(mask_a & set(b.points.tolist())) + len(mask_b & set(a.points.tolist())) - inter
            assert got == (inter / union if union else 0.0)


class DuplicatingOracle(room.OracleSegmenter):
    """Every object twice per pass (a model that fires two queries on one object)."""

    def _run_pass(self, scene):
        masks, classes, scores, semantic = super()._run_pass(scene)
        return torch.cat([masks, masks]), torch.cat([classes, classes]), torch.cat([scores, scores - 0.1]), semantic


class OneOffBlobOracle(room.OracleSegmenter):
    """The objects, plus in the first pass only a sofa 'found' on a patch of floor it sees."""

    def _run_pass(self, scene):
        masks, classes, scores, semantic = super()._run_pass(scene)
        if len(self.passes) == 1:
            p = scene.points
            floor = p[:, 2] < 0.05
            blob = floor & ((p[:, :2] - p[floor, :2].mean(0)).norm(dim=1) < 0.4)
            masks = torch.cat([masks, blob[None]])
            classes = torch.cat([classes, torch.tensor([self.classes.ids.index(6)])])
            scores = torch.cat([scores, torch.tensor([0.9])])
        return masks, classes, scores, semantic


def test_duplicates_merge_into_the_older_id():
    merged, metrics = run_stream(40, segmenter=DuplicatingOracle())
    assert merged.num_merged > 0 and merged.num_instances == len(room.OBJECTS)
    # the older id survives each merge: no object ever changes its id
    assert metrics.result()["fragmentation"] == 1.0 and metrics.result()["id_switches"] == 0
    kept, _ = run_stream(40, StreamingConfig(window=6, update_every=2, merge_iou=None), DuplicatingOracle())
    assert kept.num_merged == 0 and kept.num_instances > len(room.OBJECTS)


def test_a_one_off_detection_fades_and_is_pruned():
    config = StreamingConfig(window=6, update_every=2, prune_score=0.3)
    stream, metrics = run_stream(80, config, OneOffBlobOracle())
    sofa_ids = [t.id for t in stream._tracks if stream.segmenter.classes.ids[t.label] == 6]
    assert stream.num_pruned == 1 and len(sofa_ids) == 1  # the real sofa only
    assert metrics.result()["fragmentation"] == 1.0
    kept, _ = run_stream(80, StreamingConfig(window=6, update_every=2, prune_score=None), OneOffBlobOracle())
    assert kept.num_pruned == 0 and kept.num_instances == len(room.OBJECTS) + 1


def brute_force_matching(window_masks, window_classes, map_masks, map_classes, min_iou, observed):
    """Every injective assignment of window rows to map rows (or none), best summed IoU; the
    IoU of (i, j) over the points map instance j observed."""
    a, b = window_masks.shape[0], map_masks.shape[0]

    def iou(i, j):
        if window_classes[i] != map_classes[j]:
            return 0.0
        domain = observed[j]
        inter = (window_masks[i] & map_masks[j] & domain).sum()
        union = ((window_masks[i] | map_masks[j]) & domain).sum()
        return inter / union if union else 0.0

    best, best_pairs = -1.0, []
    for chosen in itertools.permutations(list(range(b)) + [None] * a, a):
        pairs = [(i, j) for i, j in enumerate(chosen) if j is not None]
        total = sum(iou(i, j) for i, j in pairs)
        if total > best + 1e-12:
            best, best_pairs = total, pairs
    return sorted((i, j) for i, j in best_pairs if iou(i, j) > min_iou), best


@pytest.mark.parametrize("seed", range(6))
def test_hungarian_matching_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    a, b, points = rng.integers(1, 5), rng.integers(1, 5), 30
    window = rng.random((a, points)) < 0.4
    current = rng.random((b, points)) < 0.4
    current[0] = window[0] ^ (rng.random(points) < 0.1)  # one near-duplicate
    wc, mc = rng.integers(0, 2, a), rng.integers(0, 2, b)
    mc[0] = wc[0]
    observed = current | (rng.random((b, points)) < 0.5) if seed % 2 else np.ones((b, points), bool)
    pairs = match_instances(torch.from_numpy(window), torch.from_numpy(wc), torch.from_numpy(current),
                            torch.from_numpy(mc), 0.2, observed=torch.from_numpy(observed))
    expected, _ = brute_force_matching(window, wc, current, mc, 0.2, observed)
    assert sorted(pairs) == expected
    assert (0, 0) in pairs


def test_pose_distance_is_exact_for_a_known_motion():
    a = np.eye(4)
    b = np.eye(4)
    angle = 0.3
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    b[:3, :3] = np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross  # Rodrigues
    b[:3, 3] = [0.3, -0.4, 0.0]
    translation, rotation = pose_distance(torch.from_numpy(a), torch.from_numpy(b))
    assert translation == pytest.approx(0.5, abs=1e-12)
    assert rotation == pytest.approx(angle, abs=1e-9)


def test_keyframes_need_motion_and_new_view():
    frames = list(room.frames(3, HW))
    selector = KeyframeSelector(KeyframeConfig(min_translation=0.05, min_rotation_deg=5.0, max_overlap=0.85))
    rgb, depth, K, pose = (torch.from_numpy(x) for x in frames[0])
    assert selector.consider(depth, K, pose)  # the first frame
    assert not selector.consider(depth, K, pose)  # did not move
    moved = pose.clone()
    moved[0, 3] += 0.01  # moved 1 cm, same view
    assert not selector.consider(depth, K, moved)
    stepped = pose.clone()
    stepped[:3, 3] += 0.06 * pose[:3, 2]  # 6 cm forward: moved enough, but nothing new in view
    stepped_depth = torch.from_numpy(room.render(stepped.double().numpy(), HW)).float()
    assert not selector.consider(stepped_depth, K, stepped) and selector.last_overlap > 0.85
    turned = torch.from_numpy(frames[2][3])
    assert selector.consider(torch.from_numpy(frames[2][1]), K, turned)  # 18 degrees on, new walls
    assert selector.last_overlap < 0.85


def test_bad_frames_are_skipped_and_counted():
    stream = StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=4, update_every=4, jump_patience=3))
    frames = list(room.frames(12, HW))
    rgb, depth, K, pose = frames[0]
    assert stream.add_frame(rgb, depth, K, pose, frame_id=5) == "keyframe"
    assert stream.add_frame(rgb, depth, K, pose, frame_id=5) == "repeated"
    assert stream.add_frame(*frames[1], frame_id=3) == "out_of_order"
    assert stream.add_frame(rgb, None, K, pose, frame_id=6) == "no_depth"
    assert stream.add_frame(rgb, np.zeros_like(depth), K, pose, frame_id=7) == "no_depth"
    lost = pose.copy()
    lost[:3, 3] = np.nan
    with pytest.warns(UserWarning, match="non-finite pose"):
        assert stream.add_frame(rgb, depth, K, lost, frame_id=7) == "lost_tracking"
    lost[0, 0] = np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # counted, not warned again
        assert stream.add_frame(rgb, depth, K, lost, frame_id=7) == "lost_tracking"
    jumped = pose.copy()
    jumped[0, 3] += 3.0  # a 3 m tracking glitch for one frame
    assert stream.add_frame(rgb, depth, K, jumped, frame_id=8) == "pose_jump"
    assert stream.add_frame(*frames[1], frame_id=9) in ("keyframe", "frame")  # back on track
    # a relocalisation: consecutive frames agree on the new place -> accepted at the third
    far = [f[3].copy() for f in frames[2:5]]
    for f in far:
        f[1, 3] += 2.5
    statuses = [stream.add_frame(frames[2 + j][0], frames[2 + j][1], K, far[j], frame_id=10 + j)
                for j in range(3)]
    assert statuses[:2] == ["pose_jump", "pose_jump"] and statuses[2] in ("keyframe", "frame")
    assert stream.relocalisations == 1
    assert dict(stream.skipped) == {"repeated": 1, "out_of_order": 1, "no_depth": 2, "lost_tracking": 2,
                                    "pose_jump": 3}
    assert stream.num_frames == 3
    with pytest.raises(InputError, match="frame size"):
        stream.add_frame(rgb[:, :30], depth[:30], K, far[2], frame_id=20)
    bad_pose = far[2].copy()
    bad_pose[:3, :3] *= 2.0
    with pytest.raises(InputError, match="cam_to_world"):
        stream.add_frame(rgb, depth, K, bad_pose, frame_id=21)
    with pytest.raises(InputError, match="no keyframe"):
        StreamingSegmenter(room.OracleSegmenter()).instances()
    with pytest.raises(InputError, match="update_every"):
        StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=2, update_every=3))


def test_one_pass_of_a_real_model_becomes_the_map():
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    torch.manual_seed(0)
    segmenter = Segmenter(ODIN(odin_tiny(num_classes=20)), scannet20(), config=SegmenterConfig(short_edge=None))
    config = StreamingConfig(window=3, update_every=3, new_score=0.0, min_points=1, merge_iou=None,
                             prune_points=0, prune_score=None,
                             keyframes=KeyframeConfig(min_translation=0.0, min_rotation_deg=0.0, max_overlap=1.0))
    stream = StreamingSegmenter(segmenter, config)
    for i, frame in enumerate(room.frames(3, (36, 48), frames_per_loop=12)):
        assert stream.add_frame(*frame, frame_id=i) in ("keyframe",)
    assert stream.num_updates == 1
    scene = stream.window_scene()
    masks, classes, scores, _ = segmenter._run_pass(segmenter._model_views(segmenter.prepare_targets(scene)))
    result = stream.instances()
    order = torch.argsort(-scores, stable=True)
    assert result.num_instances == int(masks.any(1).sum())
    nonempty = masks.any(1)
    keep = order[nonempty[order]]
    assert torch.equal(result.masks, masks[keep])
    torch.testing.assert_close(result.scores, scores[keep].float())
    assert torch.equal(result.instance_ids, torch.cumsum(nonempty.long(), 0)[keep])  # ids in row order


def test_superpoints_are_computed_once_per_keyframe():
    """keyframe_segments: a keyframe's new map points get their superpoints when it adds them
    (exactly segment_points of those points then); a window's segments never straddle two
    keyframes' additions and are numbered 0..S-1; off, the window carries none (the
    Segmenter computes them on the window's points)."""
    from odinseg.geometry import segment_points
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    torch.manual_seed(0)
    segmenter = Segmenter(ODIN(odin_tiny(num_classes=20)), scannet20(), config=SegmenterConfig(short_edge=None))
    every = KeyframeConfig(min_translation=0.0, min_rotation_deg=0.0, max_overlap=1.0)
    stream = StreamingSegmenter(segmenter, StreamingConfig(window=4, update_every=4, keyframes=every))
    starts = []
    for i, frame in enumerate(room.frames(3, (36, 48), frames_per_loop=12)):
        starts.append(len(stream.map))
        assert stream.add_frame(*frame, frame_id=i) == "keyframe"
        points, colors, normals = stream.map.points(torch.arange(starts[-1], len(stream.map)))
        expected = segment_points(points, normals, colors)
        added = stream._segments.data[starts[-1]:, 0]
        assert torch.equal(added - added.min(), expected)
    scene = stream.window_scene()
    local = stream._local()
    keyframe_of_point = torch.bucketize(local, torch.tensor(starts[1:]), right=True)
    segments = scene.segments
    assert torch.equal(torch.unique(segments), torch.arange(int(segments.max()) + 1))
    for segment in torch.unique(segments):
        assert torch.unique(keyframe_of_point[segments == segment]).numel() == 1
    plain = StreamingSegmenter(segmenter, StreamingConfig(window=4, update_every=4, keyframes=every,
                                                          keyframe_segments=False))
    for i, frame in enumerate(room.frames(2, (36, 48), frames_per_loop=12)):
        plain.add_frame(*frame, frame_id=i)
    assert plain.window_scene().segments is None


def test_release_memory_after_each_pass(monkeypatch):
    """release_memory hands the freed heap back once per model pass (glibc's malloc_trim where
    the C library has it) and changes nothing in the map."""
    if platform.libc_ver()[0] == "glibc":
        assert streaming.release_free_heap() is True
    calls = []
    monkeypatch.setattr(streaming, "release_free_heap", lambda: calls.append(1) or True)
    results = {}
    for release in (True, False):
        calls.clear()
        stream = StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=4, update_every=2,
                                                                            release_memory=release))
        for i, frame in enumerate(room.frames(30, HW)):
            stream.add_frame(*frame, frame_id=i)
        assert stream.num_updates >= 3
        assert len(calls) == (stream.num_updates if release else 0)
        results[release] = stream.instances()
    for name in ("masks", "scores", "instance_ids", "label_ids", "semantic"):
        assert torch.equal(getattr(results[True], name), getattr(results[False], name)), name


def test_frame_times_are_bounded_and_exact():
    """FrameTimes: count, total and longest over every frame; percentiles over the last
    RECENT frames only (numpy's percentile of those), so a stream of hours keeps 1000 floats."""
    from odinseg.inference.streaming import FrameTimes

    times = FrameTimes()
    assert times.percentile(50) == 0.0
    values = np.random.default_rng(0).exponential(0.01, 2500)
    values[7] = 3.0  # the longest, long gone from the recent frames
    for v in values:
        times.add(float(v))
    assert times.count == 2500 and len(times.recent) == FrameTimes.RECENT
    assert times.total == pytest.approx(values.sum(), rel=1e-12) and times.longest == 3.0
    for q in (50, 95):
        assert times.percentile(q) == pytest.approx(np.percentile(values[-FrameTimes.RECENT:], q), rel=1e-12)


def test_every_add_frame_call_is_timed():
    """Skipped frames count too; the summary's second line reports the times and the rate."""
    stream = StreamingSegmenter(room.OracleSegmenter(), StreamingConfig(window=4, update_every=2))
    frames = list(room.frames(12, HW))
    for i, frame in enumerate(frames):
        stream.add_frame(*frame, frame_id=i)
    stream.add_frame(*frames[-1], frame_id=11)  # repeated: skipped, still timed
    assert stream.frame_times.count == 13 and stream.skipped["repeated"] == 1
    assert 0 < stream.frame_times.percentile(50) <= stream.frame_times.longest <= stream.frame_times.total
    first, second = summarize_stream(stream).split("\n")
    assert first.startswith("12 frames accepted")
    rate = stream.num_keyframes / stream.frame_times.total
    assert second.startswith("time per frame: median ") and "(all 13 frames)" in second
    assert second.endswith(f"{rate:.2f} keyframes per second of frame time")
