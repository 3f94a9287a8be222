"""The public ScanNet benchmark file formats (docs/design.md#benchmark-files), written and read.

Instance predictions: ``P/<scene>.txt`` with one line per instance,
``pred_mask/<scene>_<k>.txt <label_id> <score>``, and each mask file one 0/1 per mesh
vertex (nonzero = inside). Instance GT ``G/<scene>.txt``: one int per vertex (class*1000 +
instance, 0 = unannotated). Semantic predictions and GT: one label id per vertex. Every
reading error names the file and line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odinseg.errors import InputError
from odinseg.evaluation.benchmarks import Benchmark
from odinseg.evaluation.instance import _as_numpy

MASK_FOLDER = "pred_mask"
# Result files the official scripts write into the prediction folder; never predictions.
OFFICIAL_OUTPUTS = frozenset({"semantic_instance_evaluation.txt", "semantic_label_evaluation.txt"})


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None


def read_int_file(path: str | Path, *, num_lines: int | None = None, expected: str = "") -> np.ndarray:
    """One integer per line -> ``int64 [N]``. ``num_lines`` checks the count (``expected``
    says where that count comes from, for the message)."""
    path = Path(path)
    data = _read_bytes(path)
    values = _parse_binary_lines(data)
    if values is None:
        lines = data.splitlines()
        try:  # int() per line: a line with two numbers, or none, fails too
            values = np.array(lines, dtype=np.int64) if lines else np.zeros(0, np.int64)
        except (ValueError, OverflowError):
            for number, line in enumerate(lines, start=1):
                try:
                    np.int64(int(line))
                except (ValueError, OverflowError):
                    raise InputError(f"{path} line {number}: expected one integer, got {line[:40]!r}") from None
            raise
    if num_lines is not None and len(values) != num_lines:
        source = f" ({expected})" if expected else ""
        raise InputError(f"{path}: {len(values)} lines, expected {num_lines}{source}")
    return values


def _parse_binary_lines(data: bytes) -> np.ndarray | None:
    """Fast path for the common "0\\n"/"1\\n" mask layout; None when the file is anything else."""
    if len(data) % 2:
        return None
    raw = np.frombuffer(data, dtype=np.uint8).reshape(-1, 2)  # [N, 2]: digit, newline
    if not (np.all(raw[:, 1] == ord("\n")) and np.all((raw[:, 0] == ord("0")) | (raw[:, 0] == ord("1")))):
        return None
    return (raw[:, 0] == ord("1")).astype(np.int64)


def write_int_file(path: str | Path, values) -> Path:
    """One integer per line."""
    path = Path(path)
    values = _as_numpy(values).reshape(-1)
    if values.size and not np.issubdtype(values.dtype, np.integer) and not np.issubdtype(values.dtype, np.bool_):
        raise InputError(f"{path}: expected integer values to write, got {values.dtype}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if values.dtype == np.bool_:
        raw = np.full((len(values), 2), ord("\n"), dtype=np.uint8)  # [N, 2]: digit, newline
        raw[:, 0] = ord("0") + values
        path.write_bytes(raw.tobytes())
    else:  # each distinct value formatted once (a label file repeats a few dozen values)
        distinct, inverse = np.unique(values, return_inverse=True)
        lines = np.array([f"{int(v)}\n".encode() for v in distinct.tolist()], dtype=object)
        path.write_bytes(b"".join(lines[inverse.reshape(-1)].tolist()))
    return path


def write_instance_predictions(folder: str | Path, scene_id: str, masks, label_ids, scores) -> Path:
    """Writes ``folder/<scene>.txt`` and ``folder/pred_mask/<scene>_<k>.txt``.

    ``masks [K, M]`` bool over mesh vertices, ``label_ids [K]`` benchmark label ids,
    ``scores [K]`` in [0, 1] (written with full precision, so reading back is exact).
    """
    folder = Path(folder)
    masks = _as_numpy(masks)
    label_ids = _as_numpy(label_ids).reshape(-1)
    scores = _as_numpy(scores).astype(np.float64).reshape(-1)
    if masks.ndim != 2 or not (len(masks) == len(label_ids) == len(scores)):
        raise InputError(f"scene {scene_id!r}: expected masks [K, M], label_ids [K], scores [K], got "
                         f"{masks.shape}, {label_ids.shape}, {scores.shape}")
    if not np.all((scores >= 0) & (scores <= 1)):
        raise InputError(f"scene {scene_id!r}: scores must be in [0, 1]")
    if any(c.isspace() for c in scene_id) or "/" in scene_id or not scene_id:
        raise InputError(f"scene id {scene_id!r}: expected a non-empty name without spaces or '/'")
    lines = []
    for k, (mask, label_id, score) in enumerate(zip(masks, label_ids.tolist(), scores.tolist())):
        relative = f"{MASK_FOLDER}/{scene_id}_{k}.txt"
        write_int_file(folder / relative, mask != 0)
        lines.append(f"{relative} {int(label_id)} {score!r}\n")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{scene_id}.txt"
    path.write_text("".join(lines))
    return path


def read_instance_prediction_arrays(folder: str | Path, scene_id: str, num_points: int, *,
                                    benchmark: Benchmark | None = None, expected: str = ""):
    """Reads ``folder/<scene>.txt`` and its masks -> ``masks bool [K, M], label_ids [K],
    scores [K]``. With ``benchmark`` label ids outside its label space are errors."""
    folder = Path(folder)
    path = folder / f"{scene_id}.txt"
    try:
        text = _read_bytes(path).decode()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    root = folder.resolve()
    entries: list[tuple[Path, int, float]] = []
    seen: dict[Path, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        where = f"{path} line {number}"
        if len(parts) != 3:
            raise InputError(f"{where}: expected '<relative mask path> <label id> <score>', got {line[:60]!r}")
        relative, label_text, score_text = parts
        if Path(relative).is_absolute():
            raise InputError(f"{where}: mask path {relative!r} must be relative to {folder}")
        mask_path = (path.parent / relative).resolve()
        if not mask_path.is_relative_to(root):
            raise InputError(f"{where}: mask path {relative!r} points outside the prediction folder {folder}")
        if mask_path in seen:
            raise InputError(f"{where}: mask file {relative!r} already listed on line {seen[mask_path]}")
        seen[mask_path] = number
        try:
            label_value = float(label_text)
            score = float(score_text)
        except ValueError:
            raise InputError(f"{where}: expected a numeric label id and score, got {label_text!r} {score_text!r}") from None
        if not np.isfinite(label_value) or label_value != round(label_value):
            raise InputError(f"{where}: label id {label_text!r} is not an integer")
        label_id = int(label_value)
        if benchmark is not None and label_id not in benchmark.label_ids:
            raise InputError(f"{where}: label id {label_id} is not in the {benchmark.name} label space")
        if not 0.0 <= score <= 1.0:
            raise InputError(f"{where}: score {score_text} is outside [0, 1]")
        entries.append((mask_path, label_id, score))
    masks = np.zeros((len(entries), num_points), dtype=bool)
    for k, (mask_path, _, _) in enumerate(entries):
        masks[k] = read_int_file(mask_path, num_lines=num_points, expected=expected) != 0
    label_ids = np.array([e[1] for e in entries], dtype=np.int64)
    scores = np.array([e[2] for e in entries], dtype=np.float64)
    return masks, label_ids, scores


def read_instance_predictions(folder: str | Path, scene_id: str, num_points: int, *,
                              benchmark: Benchmark | None = None) -> list[tuple[np.ndarray, int, float]]:
    """``folder/<scene>.txt`` -> ``list of (mask bool [M], label_id, score)`` in file order."""
    masks, label_ids, scores = read_instance_prediction_arrays(folder, scene_id, num_points,
                                                               benchmark=benchmark)
    return [(m, int(label), float(s)) for m, label, s in zip(masks, label_ids, scores)]


def write_semantic_predictions(folder: str | Path, scene_id: str, labels) -> Path:
    """``folder/<scene>.txt``: one label id per vertex."""
    return write_int_file(Path(folder) / f"{scene_id}.txt", labels)


def scene_pairs(pred_folder: str | Path, gt_folder: str | Path) -> list[tuple[str, Path, Path]]:
    """``(scene_id, prediction file, GT file)`` for every GT scene, sorted. A GT scene without
    a prediction file, or a prediction file without GT, is an input error."""
    pred_folder, gt_folder = Path(pred_folder), Path(gt_folder)
    for folder, what in ((pred_folder, "prediction"), (gt_folder, "ground-truth")):
        if not folder.is_dir():
            raise InputError(f"{folder}: {what} folder does not exist")
    gt_scenes = {p.stem: p for p in gt_folder.glob("*.txt")}
    pred_scenes = {p.stem: p for p in pred_folder.glob("*.txt") if p.name not in OFFICIAL_OUTPUTS}
    if not gt_scenes:
        raise InputError(f"{gt_folder}: no ground-truth <scene>.txt files")
    missing = sorted(set(gt_scenes) - set(pred_scenes))
    if missing:
        raise InputError(f"{pred_folder / (missing[0] + '.txt')}: missing prediction for ground-truth "
                         f"scene {missing[0]!r} ({len(missing)} scenes missing)")
    extra = sorted(set(pred_scenes) - set(gt_scenes))
    if extra:
        raise InputError(f"{pred_scenes[extra[0]]}: prediction file does not match any ground-truth "
                         f"file in {gt_folder}")
    return [(s, pred_scenes[s], gt_scenes[s]) for s in sorted(gt_scenes)]


def vertex_predictions(masks, class_indices, scores, classes, *, point_to_token=None):
    """Model instances -> benchmark predictions over mesh vertices.

    ``masks [K, T]`` bool over the model's target tokens, ``class_indices [K]`` model class
    indices into ``classes`` (a ClassList), ``scores [K]``; ``point_to_token [M]`` maps each
    vertex to its token (None: tokens are the vertices). Returns ``(masks bool [K, M],
    label_ids [K], scores [K])`` ready for ``write_instance_predictions``.
    """
    masks = _as_numpy(masks).astype(bool)
    class_indices = _as_numpy(class_indices).astype(np.int64).reshape(-1)
    if class_indices.size and (class_indices.min() < 0 or class_indices.max() >= len(classes)):
        raise InputError(f"class indices must be in [0, {len(classes)}) for class list {classes.name!r}")
    if point_to_token is not None:
        point_to_token = _as_numpy(point_to_token).astype(np.int64).reshape(-1)
        if point_to_token.size and (point_to_token.min() < 0 or point_to_token.max() >= masks.shape[1]):
            raise InputError(f"point_to_token must index the {masks.shape[1]} mask tokens")
        masks = masks[:, point_to_token]  # [K, M]
    label_ids = np.asarray(classes.ids, dtype=np.int64)[class_indices]
    return masks, label_ids, _as_numpy(scores).astype(np.float64).reshape(-1)
