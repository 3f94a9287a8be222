"""How far the synthetic benchmark's frames are from real ones, statistic by statistic.

    PYTHONPATH=$PWD python benchmarks/realism.py --synthetic ROOT [--scenes 12] [--frames 6]
        --real CAPTURE [CAPTURE ...] [--size 240 320] [--json out.json]

Each source's frames (``--frames`` evenly spaced per scene; every frame of a real capture up to
that number) go through ``odinseg.data.synthetic.realism.frame_statistics``; colour statistics
are taken after resizing the colour to ``--size`` (area interpolation), so that edge density
and sharpness compare at one size; depth statistics at the depth's own size. Prints, per
statistic, the median and interquartile range over frames for each source and the ratio of
medians (synthetic / real), largest gap first. The real captures are any path
``odinseg segment`` reads (``read_scene``).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np


def capture_frames(path, max_frames: int):
    """(rgb [H,W,3] uint8, depth [H',W'] metres) of up to ``max_frames`` evenly spaced frames."""
    from odinseg.data.formats import read_scene

    scene = read_scene(path, load_mesh=False)
    keep = np.unique(np.linspace(0, scene.num_views - 1, min(max_frames, scene.num_views)).round().astype(int))
    for index in keep:
        yield scene.rgb[index].permute(1, 2, 0).numpy(), scene.depth[index].numpy()


def source_statistics(paths, max_frames: int, size: tuple[int, int]) -> dict[str, list[float]]:
    """{statistic: [value per frame]} over every frame of ``paths``."""
    import cv2

    from odinseg.data.synthetic.realism import frame_statistics

    values: dict[str, list[float]] = {}
    for path in paths:
        for rgb, depth in capture_frames(path, max_frames):
            rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_AREA)
            for key, value in frame_statistics(rgb, depth).items():
                values.setdefault(key, []).append(value)
    return values


def summary(values: list[float]) -> dict[str, float]:
    finite = np.asarray([v for v in values if math.isfinite(v)])
    if finite.size == 0:
        return {"median": float("nan"), "q25": float("nan"), "q75": float("nan"), "frames": 0}
    q25, median, q75 = np.percentile(finite, [25, 50, 75])
    return {"median": float(median), "q25": float(q25), "q75": float(q75), "frames": int(finite.size)}


def main(argv=None) -> dict:
    from odinseg.data.splits import list_scenes

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synthetic", required=True, help="a synthetic benchmark root (odinseg synth --out)")
    parser.add_argument("--split", default="", help="its split (default: every scene)")
    parser.add_argument("--scenes", type=int, default=12, help="synthetic scenes (the first N)")
    parser.add_argument("--frames", type=int, default=6, help="frames per scene or capture")
    parser.add_argument("--real", nargs="+", required=True, help="real captures (any format segment reads)")
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv)

    synthetic = source_statistics(list_scenes(args.synthetic, args.split)[:args.scenes], args.frames,
                                  tuple(args.size))
    real = source_statistics(args.real, args.frames, tuple(args.size))
    rows = []
    for key in synthetic:
        s, r = summary(synthetic[key]), summary(real.get(key, []))
        ratio = s["median"] / r["median"] if r["median"] != 0 and math.isfinite(r["median"]) else float("nan")
        rows.append({"statistic": key, "synthetic": s, "real": r, "ratio": ratio})
    rows.sort(key=lambda row: -abs(math.log(row["ratio"])) if math.isfinite(row["ratio"]) and row["ratio"] > 0
              else 0.0)
    print(f"{'statistic':22s} {'synthetic median [IQR]':>30s} {'real median [IQR]':>30s} {'synth/real':>10s}")
    for row in rows:
        s, r = row["synthetic"], row["real"]
        print(f"{row['statistic']:22s} {s['median']:10.4g} [{s['q25']:.4g}, {s['q75']:.4g}] (n={s['frames']})"
              f" {r['median']:10.4g} [{r['q25']:.4g}, {r['q75']:.4g}] (n={r['frames']}) {row['ratio']:10.3g}")
    result = {"synthetic": args.synthetic, "real": args.real, "size": list(args.size), "rows": rows}
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=1)
    return result


if __name__ == "__main__":
    main()
