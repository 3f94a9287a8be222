"""A training run's learning curve: validation 3D AP50, 3D mIoU and 2D AP50 against training
CPU seconds (one thread) and 3D scene samples, with held-out scores marked where given.

    python benchmarks/learning_curve.py --metrics RUN/metrics.jsonl --out docs/curve.png \
        [--heldout "stage 4,2100,0.120,0.285,0.143" ...]

``--metrics``: the ``metrics.jsonl`` of ``odinseg train`` (a resumed run keeps one file, so a
run continued across stages is one curve). ``--heldout``: "label,cpu_s,AP50,mIoU,2D AP50",
held-out scores (another split than the validation rooms) drawn at that CPU time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def validation_points(path: Path) -> list[dict]:
    """One point per validation row: its step, the training CPU seconds and 3D scene samples
    so far, and the scores."""
    points, cpu_s, samples = [], 0.0, 0
    for line in path.read_text().splitlines():
        row = json.loads(line)
        if "train_cpu_seconds" in row:
            cpu_s = row["train_cpu_seconds"]
            samples = row.get("samples", {}).get("3d", samples)
        if "val/AP50" in row:
            points.append({"step": row["step"], "cpu_s": cpu_s, "samples": samples, "AP50": row["val/AP50"],
                           "mIoU": row["val/mIoU"], "2d_AP50": row.get("val2d/AP50", float("nan"))})
    return points


def main(argv=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--metrics", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--heldout", nargs="*", default=[], help='"label,cpu_s,AP50,mIoU,2D AP50"')
    parser.add_argument("--title", default="")
    args = parser.parse_args(argv)

    points = validation_points(args.metrics)
    heldout = []
    for text in args.heldout:
        label, *numbers = text.split(",")
        heldout.append((label, *map(float, numbers)))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for key, name in (("AP50", "3D AP50"), ("mIoU", "3D mIoU"), ("2d_AP50", "2D AP50")):
        axes[0].plot([p["cpu_s"] / 3600 for p in points], [p[key] for p in points], marker="o", ms=3,
                     label=f"validation {name}")
        axes[1].plot([p["samples"] for p in points], [p[key] for p in points], marker="o", ms=3,
                     label=f"validation {name}")
    for label, cpu_s, *scores in heldout:
        for score, marker in zip(scores, ("s", "D", "^")):
            axes[0].scatter([cpu_s / 3600], [score], marker=marker, color="black", s=30, zorder=3)
        axes[0].annotate(label, (cpu_s / 3600, scores[1]), textcoords="offset points", xytext=(4, 6), fontsize=8)
    if heldout:
        axes[0].scatter([], [], marker="s", color="black", label="held-out AP50 / mIoU (D) / 2D AP50 (^)")
    axes[0].set(xlabel="training CPU hours (one thread)", ylabel="score", title=args.title or "learning curve")
    axes[1].set(xlabel="3D scene samples", title="against samples")
    for axis in axes:
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out} ({len(points)} validation points)")
    return args.out


if __name__ == "__main__":
    main()
