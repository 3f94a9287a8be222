"""Human-readable tables (laid out like the official scripts print them) and result JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path


def json_ready(value):
    """NaN/inf -> None (JSON null), recursively; numpy scalars -> Python numbers."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_results_json(path: str | Path, result: dict) -> Path:
    """Writes ``result`` as JSON with NaN as null."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_ready(result), indent=2, allow_nan=False) + "\n")
    return path


def _instance_splits(result: dict) -> list[str]:
    return [key[: -len("_ap")] for key in result if key.endswith("_ap") and key != "all_ap"]


def format_instance_table(result: dict) -> str:
    """The instance script's table: per class AP, AP_50%, AP_25%, then the averages."""
    width = max([15] + [len(name) + 1 for name in result["classes"]])
    line_len = width + 49  # the script: 64 with its 15-wide name column
    head = f"{'what':<{width}}:{'AP':>15}{'AP_50%':>15}{'AP_25%':>15}"
    lines = ["", "#" * line_len, head, "#" * line_len]
    for name, values in result["classes"].items():
        lines.append(f"{name:<{width}}:{values['ap']:>15.3f}{values['ap50%']:>15.3f}{values['ap25%']:>15.3f}")
    lines.append("-" * line_len)
    lines.append(f"{'average':<{width}}:{result['all_ap']:>15.3f}{result['all_ap_50%']:>15.3f}"
                 f"{result['all_ap_25%']:>15.3f}")
    for split in _instance_splits(result):
        label = f"average {split}"
        lines.append(f"{label:<{width}}:{result[split + '_ap']:>15.3f}{result[split + '_ap_50%']:>15.3f}"
                     f"{result[split + '_ap_25%']:>15.3f}")
    lines.append("")
    return "\n".join(lines)


def format_semantic_table(result: dict, tp=None, denominator=None) -> str:
    """The semantic script's table: ``name: IoU   (tp/denominator)`` per class, then the mean."""
    width = max([14] + [len(name) for name in result["classes"]])
    lines = [f"{'classes':<{width}}   IoU", "-" * (width + 14)]
    for c, (name, values) in enumerate(result["classes"].items()):
        line = f"{name:<{width}}: {values['iou']:>5.3f}"
        if tp is not None and denominator is not None:
            line += f"   ({int(tp[c]):>6d}/{int(denominator[c]):<6d})"
        lines.append(line)
    lines.append("-" * (width + 14))
    lines.append(f"{'mean':<{width}}: {result['miou']:>5.3f}")
    for split in [k[: -len("_miou")] for k in result if k.endswith("_miou")]:
        lines.append(f"{'mean ' + split:<{width}}: {result[split + '_miou']:>5.3f}")
    return "\n".join(lines)


def format_coco_table(result: dict) -> str:
    """COCO stats, then AP per category."""
    stats = [k for k in result if k != "classes"]
    lines = ["  ".join(f"{k:>6}" for k in stats), "  ".join(f"{result[k]:>6.3f}" for k in stats), ""]
    width = max([8] + [len(name) for name in result["classes"]])
    lines.append(f"{'category':<{width}}: AP")
    for name, values in result["classes"].items():
        lines.append(f"{name:<{width}}: {values['ap']:.3f}")
    return "\n".join(lines)
