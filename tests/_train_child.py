"""Child process of the resume tests: one training run, optionally killed (SIGKILL) while it
writes a checkpoint. Usage: python _train_child.py RUN DATA MAX_STEPS MODEL [--resume]
[--kill-at-checkpoint N] [key=value ...]; MODEL is "stand_in" or "odin_tiny"."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))


def main(argv: list[str]) -> None:
    run, data, max_steps, model = argv[:4]
    rest = argv[4:]
    resume = "--resume" in rest
    kill_at = None
    if "--kill-at-checkpoint" in rest:
        kill_at = int(rest[rest.index("--kill-at-checkpoint") + 1])
    overrides = [a for a in rest if "=" in a]
    torch.set_num_threads(1)

    from odinseg.train import checkpoint as ckpt
    from odinseg.train.experiment import load_experiment
    from odinseg.train.loop import build_odin, train

    if kill_at is not None:
        write_files = ckpt._write_files

        def write_then_die(folder, **kwargs):
            if folder.name.startswith(f".tmp-step_{kill_at}-"):
                data = b"\x00" * 4096  # a partial weights file, then kill -9 mid-write
                (folder / "model.safetensors").write_bytes(data)
                os.kill(os.getpid(), signal.SIGKILL)
            return write_files(folder, **kwargs)

        ckpt._write_files = write_then_die

    config = load_experiment(None, [f"data.root={data}", f"train.max_steps={max_steps}", *overrides])
    if model == "stand_in":
        from _train_fixtures import build_stand_in

        builder = build_stand_in
    else:
        builder = build_odin
    train(config, run, resume=resume, build_model=builder, show_progress=False)


if __name__ == "__main__":
    main(sys.argv[1:])
