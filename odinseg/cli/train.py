"""``odinseg train``: train ODIN from a config file (single process or under torchrun)."""

from __future__ import annotations

import argparse

HELP = "train ODIN on ScanNet-layout scenes (resumable; multi-GPU with torchrun)"

EPILOG = """examples:
  odinseg train --config configs/odin_tiny_synthetic.yaml --data DATA --out runs/tiny
  odinseg train --config CFG --data DATA --out RUN --resume train.max_steps=20000
  torchrun --nproc_per_node=8 -m odinseg train --config configs/odin_r50_scannet.yaml --data SCANNET --out RUN
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--config", required=True, help="YAML config (see configs/)")
    parser.add_argument("--data", default=None, help="dataset folder (overrides data.root)")
    parser.add_argument("--out", required=True, help="run folder (config.yaml, metrics.jsonl, checkpoints/)")
    parser.add_argument("--max-steps", type=int, default=None, help="overrides train.max_steps")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the newest complete checkpoint in --out (fresh start if none)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. optim.lr=2e-4 data.batch_size=2")


def run(args: argparse.Namespace) -> int:
    import logging

    from odinseg.errors import InputError
    from odinseg.train.experiment import load_experiment
    from odinseg.train.loop import train

    overrides = list(args.overrides)
    if args.data is not None:
        overrides.append(f"data.root={args.data}")
    if args.max_steps is not None:
        if args.max_steps < 0:
            raise InputError(f"--max-steps: expected a non-negative integer, got {args.max_steps}")
        overrides.append(f"train.max_steps={args.max_steps}")
    config = load_experiment(args.config, overrides)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    result = train(config, args.out, resume=args.resume)
    summary = ", ".join(f"{k} {v:.4f}" for k, v in result.metrics.items())
    print(f"trained {result.step} steps into {result.run_dir}"
          + (f"; checkpoint {result.last_checkpoint}" if result.last_checkpoint else "")
          + (f"; {summary}" if summary else ""))
    return 0
