import pytest

from odinseg.data.classes import NYU40, SCANNET20, ClassList, scannet20


def test_scannet20_matches_benchmark_ids():
    classes = scannet20()
    assert classes.ids == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
    assert len(classes.instance_ids) == 18 and 1 not in classes.instance_ids
    assert all(NYU40[i] == SCANNET20[i] for i in SCANNET20)
    assert classes.name_of(28) == "shower curtain"


def test_class_list_roundtrip_and_errors():
    classes = scannet20()
    assert ClassList.from_json(classes.to_json()) == classes
    with pytest.raises(ValueError, match="label id 13"):
        classes.index_of(13)
    with pytest.raises(ValueError, match="duplicate"):
        ClassList("x", (1, 1), ("a", "b"), ())
