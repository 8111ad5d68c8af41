from pathlib import Path

import pytest

from datagen.errors import DatagenError
from datagen.recipe import load_recipe

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "blender_scenes").glob("*.yaml")))
def test_shipped_recipes_validate(name):
    r = load_recipe(ROOT / "blender_scenes" / f"{name}.yaml")
    assert r.objects.targets


def _write(tmp_path, text):
    p = tmp_path / "r.yaml"
    p.write_text(text)
    return p


BASE = "objects:\n  targets: [{object: teabox}]\n"


@pytest.mark.parametrize("extra, needles", [
    ("markers: {radius_mm: -1}\n", ["markers.radius_mm", "positive", "-1"]),
    ("cameras: {elevation_deg: [50, 10]}\n", ["cameras.elevation_deg", "above high"]),
    ("render: {resolution: [4, 4]}\n", ["render.resolution"]),
    ("render: {denoiser: optix}\n", ["render.denoiser: optix needs render.twins: full", "oidn"]),
    ("render: {twins: half}\n", ["render.twins", "influence", "full"]),
    ("lights: {colour: 3}\n", ["lights.colour", "unknown field"]),
    ("cameras: {distance_mm: [100, 9000]}\n", ["cameras.distance_mm", "room.size_mm"]),
    ("output: {rgb_format: tiff}\n", ["output.rgb_format", "tiff"]),
])
def test_bad_recipes_name_file_field_and_value(tmp_path, extra, needles):
    p = _write(tmp_path, BASE + extra)
    with pytest.raises(DatagenError) as e:
        load_recipe(p)
    msg = str(e.value)
    assert str(p) in msg
    for n in needles:
        assert n in msg


def test_overrides_are_validated(tmp_path):
    p = _write(tmp_path, BASE)
    assert load_recipe(p, {"render.samples": 3}).render.samples == 3
    with pytest.raises(DatagenError, match="render.samples"):
        load_recipe(p, {"render.samples": 0})
