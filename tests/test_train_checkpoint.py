"""Training checkpoints: atomic layout, verification, keep-last, clear errors."""

from __future__ import annotations

import json

import pytest
import torch

from odinseg.errors import InputError
from odinseg.train import checkpoint as ckpt


def save(run, step, keep_last=3, weight=None):
    model_state = {"w": torch.arange(6.0).view(2, 3) if weight is None else weight, "b": torch.zeros(2)}
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.ones(3))])
    optimizer.param_groups[0]["params"][0].grad = torch.ones(3)
    optimizer.step()
    return ckpt.save_checkpoint(run, step, model_state=model_state, model_config={"num_classes": 20},
                                classes={"name": "x", "ids": [1], "names": ["a"], "instance_ids": [1]},
                                tensors={"optimizer": optimizer.state_dict(), "rng": {"torch": torch.get_rng_state()}},
                                state={"step": step, "consumed": {"3d": step}}, keep_last=keep_last)


def test_round_trip_loads_without_pickle(tmp_path):
    path = save(tmp_path, 5)
    assert path == tmp_path / "checkpoints" / "step_5"
    assert sorted(p.name for p in path.iterdir()) == ["classes.json", "config.yaml", "manifest.json",
                                                      "model.safetensors", "state.json", "state.pt"]
    loaded = ckpt.load_checkpoint(path)
    assert loaded.step == 5 and torch.equal(loaded.model_state["w"], torch.arange(6.0).view(2, 3))
    assert loaded.model_config == {"num_classes": 20} and loaded.state["consumed"] == {"3d": 5}
    assert "state" in loaded.tensors["optimizer"] and loaded.tensors["rng"]["torch"].dtype == torch.uint8
    torch.load(path / "state.pt", weights_only=True)  # plain tensors and containers only


def test_keep_last_and_latest_ignore_partial(tmp_path):
    for step in (1, 2, 3, 4):
        save(tmp_path, step, keep_last=2)
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path)] == [3, 4]
    # a write killed before its rename leaves a hidden temporary folder: ignored, then removed
    partial = tmp_path / "checkpoints" / ".tmp-step_5-123"
    partial.mkdir()
    (partial / "model.safetensors").write_bytes(b"\x00" * 10)
    # a folder renamed into place always has its manifest; one without is not a checkpoint
    (tmp_path / "checkpoints" / "step_9").mkdir()
    assert ckpt.latest_checkpoint(tmp_path).name == "step_4"
    assert ckpt.remove_partial(tmp_path) == [partial] and not partial.exists()
    assert ckpt.latest_checkpoint(tmp_path / "nothing") is None


def test_rewriting_a_step_replaces_it(tmp_path):
    save(tmp_path, 2)
    save(tmp_path, 2, weight=torch.ones(2, 3))
    assert torch.equal(ckpt.load_checkpoint(tmp_path / "checkpoints" / "step_2").model_state["w"], torch.ones(2, 3))
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["step_2"]


def test_truncated_corrupt_and_foreign_checkpoints(tmp_path):
    path = save(tmp_path, 1)
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"step_1: model.safetensors is truncated or altered"):
        ckpt.load_checkpoint(path)
    weights.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(InputError, match="model.safetensors is corrupt"):
        ckpt.load_checkpoint(path)
    weights.write_bytes(data)
    ckpt.load_checkpoint(path)
    (path / "state.pt").unlink()
    with pytest.raises(InputError, match="state.pt is missing"):
        ckpt.load_checkpoint(path)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.safetensors").write_bytes(data)
    with pytest.raises(InputError, match=r"foreign: not an odinseg training checkpoint \(no manifest.json\)"):
        ckpt.load_checkpoint(foreign)
    (foreign / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="format 'something-else'"):
        ckpt.load_checkpoint(foreign)
    (foreign / "manifest.json").write_text('{"format": "odinseg-tr')
    with pytest.raises(InputError, match="unreadable or truncated"):
        ckpt.load_checkpoint(foreign)


def test_weights_must_fit_the_model(tmp_path):
    model = torch.nn.Linear(3, 2)
    ckpt.check_model_state(tmp_path, {"weight": torch.zeros(2, 3), "bias": torch.zeros(2)}, model)
    with pytest.raises(InputError, match=r"do not fit this model \(missing \['bias'\], unexpected \['other'\]"):
        ckpt.check_model_state(tmp_path, {"weight": torch.zeros(2, 3), "other": torch.zeros(1)}, model)
    with pytest.raises(InputError, match=r"weight weight has shape \[3, 3\], the model expects \[2, 3\]"):
        ckpt.check_model_state(tmp_path, {"weight": torch.zeros(3, 3), "bias": torch.zeros(2)}, model)
