"""odinseg.config: dataclass <-> dict/YAML, dotted overrides, one-line errors naming the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from odinseg.config import (
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from odinseg.errors import InputError


@dataclass
class Decoder:
    layers: int = 9
    dropout: float = 0.0
    norm: Literal["pre", "post"] = "post"


@dataclass
class Model:
    name: str = "odin"
    decoder: Decoder = field(default_factory=Decoder)
    strides: tuple[int, ...] = (8, 16, 32)
    voxel: float | None = None
    pair: tuple[int, str] = (1, "a")


@dataclass
class Experiment:
    model: Model = field(default_factory=Model)
    lr: float = 1e-4
    steps: list[int] = field(default_factory=lambda: [100])
    amp: bool = True
    extra: dict[str, float] = field(default_factory=dict)


def test_round_trip_dict_and_yaml(tmp_path):
    cfg = Experiment(model=Model(decoder=Decoder(layers=3), voxel=0.02), steps=[1, 2], extra={"a": 1.5})
    data = config_to_dict(cfg)
    assert data["model"]["decoder"]["layers"] == 3
    assert data["model"]["strides"] == [8, 16, 32]  # tuples become lists
    assert config_from_dict(Experiment, data) == cfg
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml", Experiment) == cfg


def test_partial_mapping_uses_defaults_or_base(tmp_path):
    assert config_from_dict(Experiment, {"lr": 3}) == Experiment(lr=3.0)
    base = Experiment(model=Model(name="tiny", decoder=Decoder(layers=2)))
    cfg = config_from_dict(Experiment, {"model": {"decoder": {"dropout": 0.5}}}, base=base)
    assert cfg.model.name == "tiny" and cfg.model.decoder == Decoder(layers=2, dropout=0.5)
    (tmp_path / "p.yaml").write_text("lr: 1e-3\nmodel:\n  strides: [4, 8]\n")
    cfg = load_config(tmp_path / "p.yaml", Experiment)
    assert cfg.lr == pytest.approx(1e-3)  # YAML 1.1 reads "1e-3" as text; float fields accept it
    assert cfg.model.strides == (4, 8)


def test_overrides_parse_values_and_check_types():
    cfg = apply_overrides(Experiment(), [
        "model.decoder.layers=6", "lr=2e-4", "steps=[10, 20]", "amp=false",
        "model.voxel=null", "model.name=swin", "model.decoder.norm=pre", "extra.w=2",
    ])
    assert cfg.model.decoder.layers == 6 and cfg.lr == pytest.approx(2e-4)
    assert cfg.steps == [10, 20] and cfg.amp is False and cfg.model.voxel is None
    assert cfg.model.name == "swin" and cfg.model.decoder.norm == "pre" and cfg.extra == {"w": 2.0}
    assert apply_overrides(cfg, ["model.voxel=0.04"]).model.voxel == pytest.approx(0.04)


@pytest.mark.parametrize("override, message", [
    ("model.decodr.layers=6", "unknown config key 'model.decodr'"),
    ("model.decoder.layerz=6", "unknown config key 'model.decoder.layerz'"),
    ("model.decoder.layers=six", "config key 'model.decoder.layers': expected int"),
    ("model.decoder.layers=1.5", "config key 'model.decoder.layers': expected int"),
    ("model.decoder.norm=mid", "config key 'model.decoder.norm': expected one of ['pre', 'post']"),
    ("amp=3", "config key 'amp': expected bool"),
    ("lr=fast", "config key 'lr': expected float"),
    ("steps=[1, x]", "config key 'steps[1]': expected int"),
    ("model.pair=[1]", "config key 'model.pair': expected 2 values"),
    ("model.decoder.layers.x=1", "config key 'model.decoder.layers' has no sub-key 'x'"),
    ("layers", "expected key=value"),
])
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(InputError) as info:
        apply_overrides(Experiment(), [override])
    text = str(info.value)
    assert message in text and "\n" not in text


def test_bad_files_give_one_line_errors(tmp_path):
    bad_key = tmp_path / "k.yaml"
    bad_key.write_text("model:\n  decoder:\n    heads: 8\n")
    with pytest.raises(InputError, match=r"k.yaml: unknown config key 'model.decoder.heads'"):
        load_config(bad_key, Experiment)
    bad_type = tmp_path / "t.yaml"
    bad_type.write_text("model:\n  decoder: 3\n")
    with pytest.raises(InputError, match=r"config key 'model.decoder': expected mapping, got 3"):
        load_config(bad_type, Experiment)
    bad_yaml = tmp_path / "y.yaml"
    bad_yaml.write_text("model: [1, 2\n")
    with pytest.raises(InputError, match=r"y.yaml: invalid YAML at line"):
        load_config(bad_yaml, Experiment)
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "missing.yaml", Experiment)
    top = tmp_path / "l.yaml"
    top.write_text("- 1\n")
    with pytest.raises(InputError, match="expected a mapping at the top level"):
        load_config(top, Experiment)
