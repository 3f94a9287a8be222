"""Training-data benchmark: CPU time to prepare one training batch, against the whole-scene reads.

    python benchmarks/data.py [--data DATA] [--sizes 120x160 480x640] [--batches 8] [--json OUT]

Per batch of the shipped recipe (3D: 2 samples x 8 views with camera drop; 2D: 16 frames), the
CPU seconds of ``SceneDataset`` / ``ImageDataset`` (a sample reads only the frames it uses, the
mesh through the per-worker cache) against the baseline in the same run: the same samples made
from whole-scene reads (``read_scannet_scene`` of every frame, then the sample's views selected;
how the loader worked before, here without its scene cache, which 2D batches of random scenes
mostly missed). Both give the same tensors (``tests/test_train_data.py``). DATA defaults to
scenes written by ``odinseg synth`` at each ``--sizes`` into a temporary folder; one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from odinseg.data.scannet import read_scannet_scene  # noqa: E402
from odinseg.data.splits import list_scenes  # noqa: E402
from odinseg.train.augment import augment_scene, augment_views  # noqa: E402
from odinseg.train.data import (  # noqa: E402
    ImageDataset,
    SceneDataset,
    class_list,
    drop_cameras,
    instance_targets_2d,
    instance_targets_3d,
    sample_frame_indices,
)
from odinseg.train.distributed import GlobalBatchSampler  # noqa: E402
from odinseg.train.experiment import load_experiment  # noqa: E402

RECIPE = REPO / "configs" / "odin_tiny_synthetic_2d3d.yaml"


def whole_scene_sample(dataset, key, mode: str):
    """The baseline: read every frame of the scene, then select the sample's views."""
    config = dataset.config
    scene = read_scannet_scene(dataset.folders[key.index], frame_stride=config.frame_stride,
                               image_size=config.image_size, load_mesh=mode == "3d")
    rng = np.random.default_rng(key.seed)
    if mode == "2d":
        frame = augment_views(scene.select_views([int(rng.integers(0, scene.num_views))]), dataset.augment, rng)
        return instance_targets_2d(frame.instance[0], frame.semantic[0], dataset.classes)
    indices = sample_frame_indices(scene.num_views, config.num_frames, config.max_stride, rng)
    indices = drop_cameras(indices, key.num_views, rng)
    return instance_targets_3d(augment_scene(scene.select_views(torch.from_numpy(indices)), dataset.augment, rng),
                               dataset.classes)


def batch_seconds(make, batches: list) -> float:
    started = time.process_time()
    for batch in batches:
        for key in batch:
            make(key)
    return (time.process_time() - started) / len(batches)


def measure(data: Path, batches: int) -> dict:
    config = load_experiment(RECIPE, [f"data.root={data}"])
    folders = list_scenes(data, "train")
    height, width = read_scannet_scene(folders[0], max_frames=1, load_mesh=False).depth.shape[1:]
    config.data.image_size = (height, width)
    classes = class_list(config.data.classes)
    rows = {}
    for mode, dataset_type, size in (("3d", SceneDataset, config.data.batch_size),
                                     ("2d", ImageDataset, config.data.batch_size_2d)):
        dataset = dataset_type(folders, classes, config.data, config.augment)
        drop = (config.data.camera_drop_prob, config.data.num_frames) if mode == "3d" else (0.0, 0)
        sampler = GlobalBatchSampler(len(dataset), size, seed=0, camera_drop=drop)
        keys = [sampler.batch(k) for k in range(batches)]
        for batch in keys[:2]:  # frame lists and meshes of some scenes read once, as in a long run
            for key in batch:
                dataset[key]
        new = batch_seconds(lambda key, d=dataset: d[key], keys)
        old = batch_seconds(lambda key, d=dataset, m=mode: whole_scene_sample(d, key, m), keys)
        rows[mode] = {"batch": size, "cpu_s": new, "whole_scene_cpu_s": old, "speedup": old / new}
        print(f"  {mode} batch of {size} at {height}x{width}: {new:.3f} s CPU vs whole-scene reads {old:.3f} s "
              f"= {old / new:.1f}x", flush=True)
    return {"height": height, "width": width, "scenes": len(folders), "batches": batches, **rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, help="odinseg synth folder (default: synthesise per --sizes)")
    parser.add_argument("--sizes", nargs="+", default=["120x160", "480x640"])
    parser.add_argument("--scenes", type=int, default=4, help="scenes to synthesise per size")
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"load average {os.getloadavg()[0]:.2f}, one thread", flush=True)
    results = []
    if args.data is not None:
        results.append(measure(args.data, args.batches))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for size in args.sizes:
                height, width = (int(x) for x in size.split("x"))
                data = Path(tmp) / size
                subprocess.run([sys.executable, "-m", "odinseg", "synth", "--out", str(data), "--scenes",
                                str(args.scenes), "--height", str(height), "--width", str(width), "--val-fraction",
                                "0", "--no-progress"], check=True, cwd=REPO, stdout=subprocess.DEVNULL)
                results.append(measure(data, args.batches))
    if args.json:
        args.json.write_text(json.dumps({"load_average": os.getloadavg()[0], "results": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
