"""Calibration statistics of a labelled scene (docs/design.md#working-at-cpu-scale;
docs/synthetic.md#calibration), computed from an ``odinseg.data.Scene`` alone, so they apply to any dataset
read back from disk as well as to freshly generated scenes.

- ``instance_views``: per object instance, the views showing at least ``min_pixels`` of it,
  and whether some view has the whole instance inside its frustum (all target points
  project into the image in front of the camera; occlusion is ignored);
- ``visible_fractions``: per object instance and view, the share of its target points the
  view sees (projected inside the image, not occluded: the exact definition is on the
  function); ``never_half_visible`` in :func:`scene_statistics` is the fraction of instances
  whose best view sees at most half of them;
- ``segment_purity``: how often superpoints cross instance boundaries;
- ``adjacent_same_class_pairs``: same-class instances whose surfaces come within ``gap``;
- ``class_guessing_accuracy``: leave-one-scene-out k-NN class guessing from colour features
  only and from shape (box size and height) features only.
"""

from __future__ import annotations

import numpy as np

from odinseg.data.classes import STUFF_IDS


def _np(tensor) -> np.ndarray:
    return tensor.detach().cpu().numpy() if hasattr(tensor, "detach") else np.asarray(tensor)


def object_instances(scene) -> list[int]:
    """Instance ids of the labelled objects (not wall/floor, not void) of a scene's cloud."""
    semantic, instance = _np(scene.semantic_points), _np(scene.instance_points)
    ids = np.unique(instance[(instance > 0) & ~np.isin(semantic, STUFF_IDS) & (semantic > 0)])
    return ids.tolist()


def instance_views(scene, min_pixels: int = 20) -> dict[int, dict]:
    """Per object instance: ``views`` (count with >= min_pixels pixels) and ``fully_inside``
    (some view's frustum contains all of its target points)."""
    points = _np(scene.points).astype(np.float64)
    instance = _np(scene.instance_points)
    frames = _np(scene.instance)
    K = _np(scene.intrinsics).astype(np.float64)
    poses = _np(scene.cam_to_world).astype(np.float64)
    height, width = frames.shape[1:]
    pixel_counts = [np.bincount(f.ravel(), minlength=int(instance.max()) + 1) for f in frames]
    out = {}
    for inst in object_instances(scene):
        xyz = points[instance == inst]
        views = sum(1 for c in pixel_counts if inst < len(c) and c[inst] >= min_pixels)
        fully = False
        for v in range(frames.shape[0]):
            R, t = poses[v, :3, :3], poses[v, :3, 3]
            cam = np.einsum("ni,ij->nj", xyz - t, R)  # world -> camera (einsum: no BLAS rounding)
            if (cam[:, 2] <= 0).any():
                continue
            x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
            uv = np.stack([K[v, 0, 0] * x + K[v, 0, 1] * y + K[v, 0, 2], K[v, 1, 1] * y + K[v, 1, 2]], 1)
            if ((uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] >= -0.5)
                    & (uv[:, 1] < height - 0.5)).all():
                fully = True
                break
        out[inst] = {"views": views, "fully_inside": fully}
    return out


def visible_fractions(scene, *, depth_tolerance: tuple[float, float] = (0.05, 0.02)
                      ) -> dict[int, np.ndarray]:
    """Per object instance: the visible fraction in every view [V] (float64).

    A target point p of instance i is visible in view v when, with the scene's intrinsics
    and (written) camera-to-world pose, it lies in front of the camera (z > 0), its
    projection falls on a pixel of the image (the pixel whose centre is nearest; pixel
    centres at integer coordinates), that pixel's instance label is i, and the pixel's depth
    reading d agrees with p's depth z: |d - z| <= a + b z with (a, b) = ``depth_tolerance``
    (5 cm + 2 %: the sensor's noise and a surface's pixel footprint). A pixel without a
    depth reading (d = 0) passes on its label alone. The visible fraction is the visible
    points' share of the instance's target points; the labels exclude other objects in
    front, the depth test the instance's own far side (a face behind its front face shows
    the front face's label).
    """
    points = _np(scene.points).astype(np.float64)
    instance = _np(scene.instance_points)
    labels = _np(scene.instance)
    depth = _np(scene.depth).astype(np.float64)
    K = _np(scene.intrinsics).astype(np.float64)
    poses = _np(scene.cam_to_world).astype(np.float64)
    ids = object_instances(scene)
    keep = np.isin(instance, ids)
    xyz, owner = points[keep], instance[keep]
    totals = np.bincount(owner, minlength=int(instance.max()) + 1).astype(np.float64)
    height, width = labels.shape[1:]
    fractions = np.zeros((len(ids), labels.shape[0]))
    for v in range(labels.shape[0]):
        R, t = poses[v, :3, :3], poses[v, :3, 3]
        cam = np.einsum("ni,ij->nj", xyz - t, R)  # world -> camera (einsum: no BLAS rounding)
        z = cam[:, 2]
        front = z > 1e-6
        zf = np.where(front, z, 1.0)
        u = K[v, 0, 0] * cam[:, 0] / zf + K[v, 0, 1] * cam[:, 1] / zf + K[v, 0, 2]
        w = K[v, 1, 1] * cam[:, 1] / zf + K[v, 1, 2]
        col, row = np.floor(u + 0.5), np.floor(w + 0.5)
        inside = front & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        index = np.flatnonzero(inside)
        r, c = row[index].astype(np.int64), col[index].astype(np.int64)
        reading = depth[v, r, c]
        ok = (labels[v, r, c] == owner[index]) & (
            (reading <= 0) | (np.abs(reading - z[index]) <= depth_tolerance[0] + depth_tolerance[1] * z[index]))
        seen = np.bincount(owner[index[ok]], minlength=totals.shape[0])
        fractions[:, v] = seen[ids] / np.maximum(totals[ids], 1.0)
    return {inst: fractions[k] for k, inst in enumerate(ids)}


def segment_purity(segments: np.ndarray, instance: np.ndarray) -> dict[str, float]:
    """Superpoints crossing instances: ``crossing_segments`` (fraction of segments holding
    points of two or more instances, void counting as one), ``crossing_points`` (fraction of
    points not in their segment's majority instance: what a segment-level oracle gets wrong)."""
    segments, instance = np.asarray(segments), np.asarray(instance)
    _, seg = np.unique(segments, return_inverse=True)
    _, inst = np.unique(instance, return_inverse=True)
    pairs, counts = np.unique(seg * (inst.max() + 1) + inst, return_counts=True)
    pair_seg = pairs // (inst.max() + 1)
    per_segment = np.bincount(pair_seg, minlength=seg.max() + 1)
    majority = np.zeros(seg.max() + 1, dtype=np.int64)
    np.maximum.at(majority, pair_seg, counts)
    return {"num_segments": int(seg.max() + 1),
            "crossing_segments": float((per_segment > 1).mean()),
            "crossing_points": float(1.0 - majority.sum() / segments.shape[0])}


def adjacent_same_class_pairs(scene, gap: float = 0.025) -> int:
    """Pairs of object instances of one class whose target points come within ``gap`` m."""
    from scipy.spatial import cKDTree

    points = _np(scene.points).astype(np.float64)
    semantic, instance = _np(scene.semantic_points), _np(scene.instance_points)
    ids = object_instances(scene)
    label = {i: int(np.bincount(semantic[instance == i]).argmax()) for i in ids}
    pairs = 0
    for a_index, a in enumerate(ids):
        tree = cKDTree(points[instance == a])
        for b in ids[a_index + 1:]:
            if label[a] != label[b]:
                continue
            distance, _ = tree.query(points[instance == b], k=1, distance_upper_bound=gap)
            pairs += int(np.isfinite(distance).any())
    return pairs


def scene_statistics(scene, raw_segments: np.ndarray | None = None, min_pixels: int = 20) -> dict:
    """Calibration numbers of one scene (see the module docstring)."""
    views = instance_views(scene, min_pixels)
    counts = [v["views"] for v in views.values()]
    best = np.array([f.max() if f.size else 0.0 for f in visible_fractions(scene).values()])
    seen_3 = np.array(counts) >= 3
    depth = _np(scene.depth)
    stats = {
        "scene_id": scene.scene_id,
        "num_views": scene.num_views,
        "num_points": scene.num_points,
        "num_object_instances": len(views),
        "never_fully_in_frame": float(np.mean([not v["fully_inside"] for v in views.values()]))
        if views else 0.0,
        "never_half_visible": float(np.mean(best <= 0.5)) if best.size else 0.0,
        # among the instances seen in >= 3 views: what cross-view fusion has to put together
        "never_half_visible_seen_3": float(np.mean(best[seen_3] <= 0.5)) if seen_3.any() else 0.0,
        "median_best_visible_fraction": float(np.median(best)) if best.size else 0.0,
        "median_views_per_instance": float(np.median(counts)) if counts else 0.0,
        "mean_views_per_instance": float(np.mean(counts)) if counts else 0.0,
        "instances_in_5_views": float(np.mean([c >= 5 for c in counts])) if counts else 0.0,
        "adjacent_same_class_pairs": adjacent_same_class_pairs(scene),
        "valid_depth": float((depth > 0).mean()),
    }
    instance = _np(scene.instance_points)
    if scene.segments is not None:
        stats["segments"] = segment_purity(_np(scene.segments), instance)
    if raw_segments is not None:
        stats["raw_segments"] = segment_purity(raw_segments, instance)
    return stats


def instance_features(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object instance: colour features [I,6] (mean, std of RGB), shape features [I,5]
    (sorted horizontal extents, vertical extent, bottom and top height), labels [I]."""
    points = _np(scene.points).astype(np.float64)
    colors = _np(scene.colors).astype(np.float64) / 255.0
    semantic, instance = _np(scene.semantic_points), _np(scene.instance_points)
    color_f, shape_f, labels = [], [], []
    for inst in object_instances(scene):
        mask = instance == inst
        xyz, rgb = points[mask], colors[mask]
        extent = xyz.max(0) - xyz.min(0)
        color_f.append(np.concatenate([rgb.mean(0), rgb.std(0)]))
        shape_f.append([max(extent[0], extent[1]), min(extent[0], extent[1]), extent[2],
                        xyz[:, 2].min(), xyz[:, 2].max()])
        labels.append(int(np.bincount(semantic[mask]).argmax()))
    return np.array(color_f).reshape(-1, 6), np.array(shape_f).reshape(-1, 5), np.array(labels, dtype=np.int64)


def class_guessing_accuracy(scenes, k: int = 5) -> dict[str, float]:
    """Leave-one-scene-out k-NN accuracy of guessing object classes from colour alone and
    from shape alone (features standardised on the training scenes), plus the majority-class
    rate for reference."""
    per_scene = [instance_features(s) for s in scenes]
    result = {}
    for name, column in (("color", 0), ("shape", 1)):
        correct = total = 0
        for held in range(len(per_scene)):
            train = [f for i, f in enumerate(per_scene) if i != held]
            x_train = np.concatenate([f[column] for f in train])
            y_train = np.concatenate([f[2] for f in train])
            x_test, y_test = per_scene[held][column], per_scene[held][2]
            if x_train.shape[0] == 0 or x_test.shape[0] == 0:
                continue
            mean, std = x_train.mean(0), x_train.std(0) + 1e-9
            a, b = (x_train - mean) / std, (x_test - mean) / std
            distance = ((b[:, None, :] - a[None, :, :]) ** 2).sum(-1)
            nearest = np.argsort(distance, axis=1, kind="stable")[:, :k]
            for row, truth in zip(y_train[nearest], y_test):
                values, votes = np.unique(row, return_counts=True)
                correct += int(values[votes.argmax()] == truth)
                total += 1
        result[f"{name}_only"] = correct / max(total, 1)
    labels = np.concatenate([f[2] for f in per_scene]) if per_scene else np.zeros(0, np.int64)
    result["majority_class"] = float(np.bincount(labels).max() / labels.shape[0]) if labels.size else 0.0
    result["num_instances"] = int(labels.shape[0])
    return result


def oracle_segment_predictions(segments: np.ndarray, instance: np.ndarray, semantic: np.ndarray
                               ) -> list[tuple[np.ndarray, int, float]]:
    """The best any segment-level method can do: every segment goes to its majority
    instance; one prediction (mask [M], label, score 1) per labelled object instance."""
    segments, instance, semantic = np.asarray(segments), np.asarray(instance), np.asarray(semantic)
    _, seg = np.unique(segments, return_inverse=True)
    _, inst = np.unique(instance, return_inverse=True)
    width = inst.max() + 1
    pairs, counts = np.unique(seg * width + inst, return_counts=True)
    order = np.lexsort((-counts, pairs // width))
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = (pairs // width)[order][1:] != (pairs // width)[order][:-1]
    majority = np.empty(seg.max() + 1, dtype=np.int64)
    majority[(pairs // width)[order][first]] = (pairs % width)[order][first]
    owner = np.unique(instance)[majority[seg]]  # each point's segment's majority instance id
    preds = []
    for object_id in np.unique(instance[instance > 0]).tolist():
        label = int(np.bincount(semantic[instance == object_id]).argmax())
        mask = owner == object_id
        if mask.any():
            preds.append((mask, label, 1.0))
    return preds


def remove_planes(points: np.ndarray, normals: np.ndarray, rng: np.random.Generator, *,
                  threshold: float = 0.02, min_fraction: float = 0.03, max_planes: int = 8,
                  hypotheses: int = 200, sample: int = 20000) -> np.ndarray:
    """RANSAC-style removal of the dominant planes (floor, walls): planes proposed from a point
    and its normal, scored on a subsample; returns the bool mask [M] of plane points."""
    removed = np.zeros(points.shape[0], dtype=bool)
    for _ in range(max_planes):
        remaining = np.flatnonzero(~removed)
        if remaining.shape[0] < 3:
            break
        probe = rng.choice(remaining, min(sample, remaining.shape[0]), replace=False)
        seeds = rng.choice(probe, min(hypotheses, probe.shape[0]), replace=False)
        n, d = normals[seeds], -np.einsum("ij,ij->i", normals[seeds], points[seeds])
        distance = np.abs(points[probe] @ n.T + d)  # [S,H]
        aligned = np.abs(normals[probe] @ n.T) > 0.9
        best = int(np.argmax(((distance < threshold) & aligned).sum(0)))
        inliers = remaining[(np.abs(points[remaining] @ n[best] + d[best]) < threshold)
                            & (np.abs(normals[remaining] @ n[best]) > 0.9)]
        if inliers.shape[0] < min_fraction * points.shape[0]:
            break
        removed[inliers] = True
    return removed


def size_baseline_predictions(points: np.ndarray, normals: np.ndarray, train_shapes: np.ndarray,
                              train_labels: np.ndarray, rng: np.random.Generator, *,
                              radius: float = 0.05, min_points: int = 100, k: int = 5
                              ) -> list[tuple[np.ndarray, int, float]]:
    """A non-learned instance baseline: remove the dominant planes, take connected components
    of the rest (points within ``radius``), label each by the k nearest training instances'
    shape features (:func:`instance_features`). Returns (mask [M], label, score) per cluster."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    keep = np.flatnonzero(~remove_planes(points, normals, rng))
    if keep.shape[0] == 0:
        return []
    pairs = cKDTree(points[keep]).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(keep),) * 2)
    _, component = connected_components(graph, directed=False)
    mean, std = train_shapes.mean(0), train_shapes.std(0) + 1e-9
    reference = (train_shapes - mean) / std
    preds = []
    for c in np.flatnonzero(np.bincount(component) >= min_points):
        members = keep[component == c]
        xyz = points[members]
        extent = xyz.max(0) - xyz.min(0)
        feature = (np.array([max(extent[0], extent[1]), min(extent[0], extent[1]), extent[2],
                             xyz[:, 2].min(), xyz[:, 2].max()]) - mean) / std
        nearest = np.argsort(((reference - feature) ** 2).sum(1), kind="stable")[:k]
        values, votes = np.unique(train_labels[nearest], return_counts=True)
        mask = np.zeros(points.shape[0], dtype=bool)
        mask[members] = True
        preds.append((mask, int(values[votes.argmax()]), float(votes.max() / k)))
    return preds
