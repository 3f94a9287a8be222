"""Class-balanced synthetic datasets: room types in turn, every class a type can hold present,
the per-split minimum refused up front when unreachable and counted in class_counts.json;
unbalanced rooms are drawn exactly as before (recorded rooms of the previous generator)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from odinseg.data.synthetic import LayoutConfig, SynthConfig
from odinseg.data.synthetic.dataset import guaranteed_class_counts, split_sizes, write_dataset
from odinseg.data.synthetic.layout import (
    ROOM_CLASSES,
    ROOM_TYPES,
    balanced_room_type,
    generate_layout,
    required_classes,
)
from odinseg.errors import InputError

FIXTURE = Path(__file__).parent / "fixtures" / "synth_layouts_unbalanced.json"


def test_unbalanced_rooms_are_unchanged():
    for record in json.loads(FIXTURE.read_text()):
        layout = generate_layout(np.random.default_rng(record["seed"]))
        assert layout.room_type == record["room_type"]
        assert [o.label for o in layout.objects] == record["labels"]
        np.testing.assert_allclose(layout.size, record["size"], atol=1e-6)
        centres = np.array([p.center for p in layout.primitives])
        np.testing.assert_allclose(centres[:: max(1, len(centres) // 8)][:8], record["centres"], atol=1e-6)


@pytest.mark.parametrize("room_type", ROOM_TYPES)
def test_a_balanced_room_holds_every_class_of_its_type(room_type):
    config = LayoutConfig(balance=True)
    for seed in range(8):
        layout = generate_layout(np.random.default_rng(seed), config, room_type)
        labels = {o.label for o in layout.objects}
        assert required_classes(room_type) <= labels, (seed, required_classes(room_type) - labels)
        assert layout.room_type == room_type


def test_every_scannet20_class_has_a_room_type():
    from odinseg.data.classes import scannet20

    held = set().union(*(required_classes(t) for t in ROOM_TYPES))
    assert held == set(scannet20().names)
    assert {c for t in ("bathroom",) for c in ROOM_CLASSES[t]} >= {"toilet", "bathtub", "shower curtain"}


def test_room_types_cycle_so_any_six_scenes_hold_each_type():
    for first in range(7):
        assert Counter(balanced_room_type(i) for i in range(first, first + 6)) == Counter(ROOM_TYPES)
    counts = guaranteed_class_counts(3, 12)  # two rooms of each type
    assert counts["shower curtain"] == 2 and counts["sink"] == 4 and counts["wall"] == 12
    assert counts["chair"] == 2 * sum("chair" in ROOM_CLASSES[t] for t in ROOM_TYPES)


def test_split_sizes():
    assert split_sizes(132, 0.0909, 0.0) == {"train": 120, "val": 12, "test": 0}
    assert split_sizes(30, 0.2, 0.2) == {"train": 18, "val": 6, "test": 6}
    with pytest.raises(InputError, match="test fraction"):
        split_sizes(10, 0.2, 1.0)


def tiny(balance: bool) -> SynthConfig:
    return SynthConfig(num_frames=1, height=12, width=16, point_spacing=0.1, layout=LayoutConfig(balance=balance))


def test_minimum_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "data"
    with pytest.raises(InputError, match=r"the val split's 6 scenes hold at least 1 .*2 per class"):
        write_dataset(out, 18, 0, tiny(True), val_fraction=6 / 18, min_per_class=2, progress=False)
    assert not out.exists()
    with pytest.raises(InputError, match="needs a balanced dataset"):
        write_dataset(out, 12, 0, tiny(False), min_per_class=1, progress=False)


def test_class_counts_per_split(tmp_path):
    out = write_dataset(tmp_path / "data", 12, 3, tiny(True), val_fraction=0.0, test_fraction=0.5,
                        min_per_class=1, progress=False)
    record = json.loads((out / "class_counts.json").read_text())
    assert set(record["splits"]) == {"train", "test"} and record["below_minimum"] == {}
    assert (out / "splits" / "test.txt").read_text().split() == [f"scene{i:04d}_00" for i in range(6, 12)]
    for split, first in (("train", 0), ("test", 6)):
        counts = record["splits"][split]["instances"]
        assert record["splits"][split]["scenes"] == 6
        for name, least in guaranteed_class_counts(first, 6).items():
            assert counts[name] >= least, (split, name)
        # the counts are the scenes' own labels: compare with the written aggregation files
        seen = Counter()
        for i in range(first, first + 6):
            groups = json.loads((out / f"scene{i:04d}_00" / f"scene{i:04d}_00.aggregation.json").read_text())
            seen.update(g["label"] for g in groups["segGroups"])
        assert {k: v for k, v in counts.items() if v} == dict(seen)
