"""AdamW parameter groups and the learning-rate schedule."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from odinseg.train.optim import (
    OptimConfig,
    build_optimizer,
    lr_factor,
    parameter_groups,
    set_learning_rate,
)


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3), nn.GroupNorm(2, 4), nn.Linear(4, 4))
        self.backbone.add_module("fusion3d", nn.Sequential(nn.Linear(4, 4), nn.LayerNorm(4)))
        self.queries = nn.Embedding(5, 4)
        self.level_embed = nn.Parameter(torch.zeros(3, 4))
        self.head = nn.Linear(4, 2)
        self.frozen = nn.Linear(4, 4)
        self.frozen.requires_grad_(False)


def test_groups_split_backbone_and_decay():
    model = Toy()
    config = OptimConfig(lr=1e-3, weight_decay=0.05, backbone_lr_multiplier=0.1, fusion_keywords=("fusion",))
    groups = parameter_groups(model, config)
    by_param = {id(p): g for g in groups for p in g["params"]}
    named = dict(model.named_parameters())
    trainable = [n for n, p in named.items() if p.requires_grad]
    assert sorted(id(named[n]) for n in trainable) == sorted(by_param)  # each exactly once, frozen left out

    def group(name):
        g = by_param[id(named[name])]
        return g["lr"], g["weight_decay"]

    assert group("backbone.0.weight") == (pytest.approx(1e-4), 0.05)  # backbone conv: lr x0.1, decay
    assert group("backbone.0.bias") == (pytest.approx(1e-4), 0.0)  # biases: no decay
    assert group("backbone.1.weight") == (pytest.approx(1e-4), 0.0)  # norms: no decay
    assert group("backbone.fusion3d.0.weight") == (pytest.approx(1e-3), 0.05)  # new 3D layer: full lr
    assert group("backbone.fusion3d.1.weight") == (pytest.approx(1e-3), 0.0)
    assert group("queries.weight") == (pytest.approx(1e-3), 0.0)  # embeddings: no decay
    assert group("level_embed") == (pytest.approx(1e-3), 0.0)
    assert group("head.weight") == (pytest.approx(1e-3), 0.05)
    optimizer = build_optimizer(model, config)
    assert isinstance(optimizer, torch.optim.AdamW)


def test_odin_groups():
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    model = ODIN(odin_tiny())
    groups = {g["name"]: g for g in parameter_groups(model, OptimConfig())}
    names = {id(p): n for n, p in model.named_parameters()}
    backbone = [names[id(p)] for key in ("backbone_decay", "backbone_no_decay") if key in groups
                for p in groups[key]["params"]]
    assert backbone and all(n.startswith("backbone.") for n in backbone)
    head = [names[id(p)] for g in groups.values() if not g["name"].startswith("backbone") for p in g["params"]]
    assert any(n.startswith("backbone_fusion.") for n in head)  # the 3D layers in the backbone: full lr
    no_decay = {names[id(p)] for g in groups.values() if g["weight_decay"] == 0 for p in g["params"]}
    assert "mask_decoder.query_feat.weight" in no_decay and "pixel_decoder.level_embed" in no_decay


def test_lr_schedule():
    config = OptimConfig(lr=1e-4, warmup_steps=10, warmup_factor=0.001, lr_drops=(100, 200), lr_drop_factor=0.1)
    assert lr_factor(0, config) == pytest.approx(0.001)
    assert lr_factor(5, config) == pytest.approx(0.001 * 0.5 + 0.5)
    assert lr_factor(10, config) == 1.0 and lr_factor(99, config) == 1.0
    assert lr_factor(100, config) == pytest.approx(0.1) and lr_factor(250, config) == pytest.approx(0.01)
    model = Toy()
    optimizer = build_optimizer(model, OptimConfig(lr=1e-4, lr_drops=(3,), warmup_steps=0))
    assert set_learning_rate(optimizer, 3, OptimConfig(lr=1e-4, lr_drops=(3,), warmup_steps=0)) == pytest.approx(1e-5)
    lrs = sorted({g["lr"] for g in optimizer.param_groups})
    assert lrs == [pytest.approx(1e-6), pytest.approx(1e-5)]
