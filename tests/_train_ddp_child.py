"""Child of the DDP test: one forward/backward of ODIN (float64) on global batch 0, gradients
saved by rank 0. Run under torchrun (2 gloo processes, 1 sample each) or alone (2 samples).
Usage: python _train_ddp_child.py DATA OUT_FILE PER_RANK_BATCH"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))


def main(data: str, out: str, per_rank_batch: int) -> None:
    torch.set_num_threads(1)
    from odinseg.config import apply_overrides
    from odinseg.data.classes import scannet20
    from odinseg.data.splits import list_scenes
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny
    from odinseg.train.augment import AugmentConfig
    from odinseg.train.criterion import LossConfig, SetCriterion
    from odinseg.train.data import DataConfig, SceneDataset, collate
    from odinseg.train.distributed import (
        GlobalBatchSampler,
        all_reduce_sum,
        init_distributed,
        shutdown_distributed,
        wrap_model,
    )

    context = init_distributed("cpu")
    classes = scannet20()
    config = apply_overrides(odin_tiny(len(classes)), ["decoder.num_queries=8", "decoder.layers=2",
                                                       "pixel_decoder.num_layers=1"])
    torch.manual_seed(0)
    model = ODIN(config).double()  # float64: sums in any order agree to ~1e-15
    dataset = SceneDataset(list_scenes(data, "train"), classes, DataConfig(root=data, num_frames=2),
                           AugmentConfig(crop_size=32))
    sampler = GlobalBatchSampler(len(dataset), per_rank_batch, seed=11, rank=context.rank,
                                 world_size=context.world_size, camera_drop=(0.5, 2))
    batch = collate([dataset[key] for key in sampler.batch(0)])
    net = wrap_model(model, context)
    criterion = SetCriterion(LossConfig(num_points=300), len(classes),
                             all_reduce=all_reduce_sum if context.distributed else None,
                             world_size=context.world_size)
    output = net(batch.inputs)
    criterion(output, batch.targets, batch.seeds).loss.backward()
    # distributed validation: each rank evaluates every other scene, rank 0 merges
    from odinseg.train.experiment import load_experiment
    from odinseg.train.validation import validate

    experiment = load_experiment(None, [f"data.root={data}"])
    metrics = validate(model, list_scenes(data, "val"), classes, experiment, context.device, context=context)
    if context.is_main:
        grads = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
        torch.save({"grads": grads, "seeds": batch.seeds, "metrics": metrics}, out)
    else:
        assert metrics == {}
    shutdown_distributed()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
