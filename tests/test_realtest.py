"""Matching a real dataset's objects to the study's (its ids are its own), and the split spec."""
from __future__ import annotations

import json

import pytest

from datagen.errors import DatagenError
from datagen.pose.realtest import match_objects, parse_spec


def _models(d, info, names=None):
    d.mkdir(parents=True)
    (d / "models_info.json").write_text(json.dumps(info))
    if names is not None:
        (d / "names.json").write_text(json.dumps(names))
    return d


def _obj(diam, x, y, z):
    return {"diameter": diam, "size_x": x, "size_y": y, "size_z": z}


def test_objects_match_by_geometry_by_name_and_never_by_guess(tmp_path):
    ours = _models(tmp_path / "ours", {"1": _obj(180.0, 60, 90, 140), "2": _obj(120.0, 66, 66, 100)},
                   {"teabox": 1, "can": 2})
    # the same meshes under other ids (sizes listed in another axis order, 0.5 % apart), plus a third object
    real = _models(tmp_path / "real", {"5": _obj(120.5, 100, 66, 66), "9": _obj(180.0, 140, 60, 90),
                                       "11": _obj(300.0, 100, 200, 250)})
    assert match_objects(ours, real) == {9: 1, 5: 2}
    assert match_objects(ours, real, wanted={2}) == {5: 2}
    # names win where both sides have them, whatever the sizes
    named = _models(tmp_path / "named", {"3": _obj(999.0, 1, 1, 1), "4": _obj(1.0, 1, 1, 1)}, {"can": 3, "mug": 4})
    assert match_objects(ours, named) == {3: 2}
    # two real objects of one size: ambiguous, says how to resolve it
    twins = _models(tmp_path / "twins", {"1": _obj(120.0, 66, 66, 100), "2": _obj(120.0, 66, 100, 66)})
    with pytest.raises(DatagenError, match="names.json"):
        match_objects(ours, twins)
    # nothing in common: names the file and the fix
    other = _models(tmp_path / "other", {"1": _obj(500.0, 100, 200, 300)})
    with pytest.raises(DatagenError, match=r"other/models_info.json: none of its objects .* objects.models_dir"):
        match_objects(ours, other)


def test_real_test_spec_names_a_split_folder(tmp_path):
    (tmp_path / "ycbv" / "test").mkdir(parents=True)
    (tmp_path / "ycbv" / "val").mkdir()
    assert parse_spec(str(tmp_path / "ycbv")) == (tmp_path / "ycbv", "test")
    assert parse_spec(f"{tmp_path / 'ycbv'}:val") == (tmp_path / "ycbv", "val")
    with pytest.raises(DatagenError, match="no split folder .*DIR\\[:SPLIT\\]"):
        parse_spec(f"{tmp_path / 'ycbv'}:train")
