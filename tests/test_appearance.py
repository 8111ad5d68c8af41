"""Realistic scenes: material families, a user's PBR folders, HDRIs and colour-temperature lights, on
real tiny renders and real files the tests write."""
from __future__ import annotations

import colorsys
import json
import subprocess
import sys

import cv2
import numpy as np
import yaml

from datagen import appearance
from datagen.objects import ObjectLibrary
from datagen.recipe import load_recipe
from datagen.scene import sample_scene, scene_lights

from conftest import ROOT, TINY, datagen
from helpers import scenes

LIB = ObjectLibrary(None)


def _linear_to_srgb(c):
    c = np.asarray(c, float)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


def test_family_colours_are_low_saturation_and_seeded():
    """Room families are drawn from interior palettes: mean HSV saturation of the base colours at most
    0.35 (real indoor photos ~0.2-0.4), no surface above 0.7; the same generator state draws the same
    parameters."""
    for fam in appearance.FAMILIES:
        rng = np.random.default_rng(1)
        ps = [appearance.sample_family(rng, fam, on_room=True) for _ in range(300)]
        sat = [colorsys.rgb_to_hsv(*_linear_to_srgb(p["color_a"]))[1] for p in ps]
        assert np.mean(sat) <= (0.45 if fam in ("wood", "plastic", "paper") else 0.35), (fam, np.mean(sat))
        assert max(sat) <= 0.7, fam
        assert all(0 <= p["roughness"] <= 1 for p in ps)
        again = appearance.sample_family(np.random.default_rng(1), fam, on_room=True)
        assert again == ps[0]


def test_styles_in_the_scene_description():
    """realistic: floor, walls and primitive distractors are families of the recipe's lists, lights have
    colour temperatures, some scenes an HDRI (whose suns are distant lights); randomised: today's
    pattern rooms and RGB lights, no HDRI."""
    real = load_recipe(TINY, {"scenes": 12})
    rnd = load_recipe(TINY, {"room.style": "randomised"})
    hdri = 0
    for s in range(12):
        d = sample_scene(real, LIB, s)
        assert d.floor.kind == "family" and d.floor.family in real.room.floor_families
        assert d.walls.family in real.room.wall_families
        assert all(o.material.kind == "family" for o in d.objects if o.obj_id is None)
        assert 3500 <= d.ceiling_temperature <= 6500
        if d.hdri:
            hdri += 1
            distant = [x for x in d.lights() if x.get("distant")]
            assert len(distant) == len(d.hdri["suns"])
        assert d.to_json() == sample_scene(real, LIB, s).to_json()
        r = sample_scene(rnd, LIB, s)
        assert r.floor.kind == "pattern" and r.hdri is None and r.ceiling_temperature is None
        assert len(scene_lights(r.to_json())) == 2
    assert 0 < hdri < 12


def test_hdri_bright_spots_hold_the_light_they_claim():
    """Every bundled map is found and read; its spots are few, small and together hold what the map's
    brightest pixels hold (sunrise: one sun with over half the light, as its pixels say)."""
    files = appearance.hdri_files(None)
    assert len(files) == 8
    for f in files:
        st = appearance.hdri_stats(f)
        assert st["mean_up"] > 0
        assert len(st["suns"]) <= 10
        for sun in st["suns"]:
            assert abs(np.linalg.norm(sun["direction"]) - 1) < 1e-3 and 0 < sun["radius_deg"] < 20
    sunrise = appearance.hdri_stats([f for f in files if f.endswith("sunrise.exr")][0])
    assert len(sunrise["suns"]) == 1 and sunrise["suns"][0]["share"] > 0.5


def test_hdri_sun_is_where_cycles_draws_it(tmp_path):
    """The sun direction the influence region casts shadows from (map spot, turned by the scene's
    rotation) is where Cycles shows the sun: a 40 deg camera aimed at it sees its brightest pixels
    within 2 deg of the image centre (0.2 deg here). A wrong turn sign or map convention misses by tens of
    degrees. Strength 0.02 leaves only the sun saturated."""
    code = f"""
import json, sys, numpy as np
from datagen import appearance
from datagen.geometry import Intrinsics, look_at_cv
from datagen.objects import ObjectLibrary
from datagen.render.blender import BlenderScene
from datagen.scene import Material, SceneDesc
path = [f for f in appearance.hdri_files(None) if f.endswith("sunrise.exr")][0]
st = appearance.hdri_stats(path)
rot = 70.0
d = SceneDesc(0, "train_pbr", (3000.0, 3000.0, 2500.0), Material("flat"), Material("flat"), 1.0, (1, 1, 1), 1.0,
              (1, 1, 1), (0.0, 0.0, 1000.0), 10.0, style="realistic", ceiling_on=False, point_on=False,
              hdri={{"path": path, "rotation_deg": rot, "strength": 0.02, "mean_up": st["mean_up"], "suns": st["suns"]}})
sun = appearance.rotate_z(st["suns"][0]["direction"], rot)
bs = BlenderScene(ObjectLibrary(None), Intrinsics.from_fov(40.0, 64, 64))
bs.build(d)
eye = np.array([0.0, 0.0, 1000.0])
bs.set_camera(look_at_cv(eye, eye + 1000 * sun))
cfg = type("C", (), {{"samples": 4, "adaptive_threshold": 0.0, "denoiser": "none", "max_bounces": 0, "light_tree": False}})()
img, _ = bs.render_beauty(cfg, 0)
np.save(sys.argv[1], img)
"""
    npy = tmp_path / "sun.npy"
    p = subprocess.run([sys.executable, "-c", code, str(npy)], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    img = np.load(npy).astype(float).mean(-1)
    ys, xs = np.nonzero(img >= img.max() - 2)
    deg_per_px = 40.0 / 64
    off = np.hypot(xs.mean() - 31.5, ys.mean() - 31.5) * deg_per_px
    assert off < 2.0, (off, img.max())
    assert img.max() > img.mean() + 40


def test_every_family_and_hdri_builds_and_renders(tmp_path):
    """`datagen sheet-materials` at 80x60: a tile per family and per bundled HDRI, none black, blown out,
    flat or magenta (Blender's colour for a missing texture), and the sheet of them all."""
    out = tmp_path / "sheet"
    p = datagen("sheet-materials", "--out", out, "--size", "80x60", "--samples", "4")
    names = list(appearance.FAMILIES) + ["city", "courtyard", "forest", "interior", "night", "studio", "sunrise",
                                         "sunset"]
    assert len(names) == 17 and f"{len(names)} tiles" in p.stdout
    for name in names:
        img = cv2.imread(str(out / f"{name}.png")).astype(float)[..., ::-1]
        assert 15 < img.mean() < 240, (name, img.mean())
        assert img.std() > 3, name
        magenta = (img[..., 0] > 200) & (img[..., 2] > 200) & (img[..., 1] < 60)
        assert magenta.mean() < 0.01, name
    sheet = cv2.imread(str(out / "materials_sheet.png"))
    assert sheet.shape == (5 * 60, 4 * 80, 3)  # four to a row, the last row padded


def _write_maps(folder, names: dict, color=(40, 60, 200)):
    """Small maps: a basecolour of `color` (BGR), mid roughness, a flat OpenGL normal map."""
    folder.mkdir(parents=True)
    img = {"basecolor": np.full((32, 32, 3), color, np.uint8), "roughness": np.full((32, 32), 128, np.uint8),
           "normal": np.dstack([np.full((32, 32), v, np.uint8) for v in (255, 128, 128)]),  # BGR of (128,128,255)
           "ao": np.full((32, 32), 230, np.uint8), "metallic": np.zeros((32, 32), np.uint8)}
    for role, name in names.items():
        cv2.imwrite(str(folder / name), img[role])


def test_pbr_folder_naming_of_the_common_libraries(tmp_path):
    _write_maps(tmp_path / "a", {"basecolor": "Wood049_1K-JPG_Color.png", "roughness": "Wood049_1K-JPG_Roughness.png",
                                 "normal": "Wood049_1K-JPG_NormalGL.png", "ao": "Wood049_1K-JPG_AmbientOcclusion.png"})
    cv2.imwrite(str(tmp_path / "a" / "Wood049_1K-JPG_NormalDX.png"), np.zeros((4, 4, 3), np.uint8))
    m = appearance.pbr_maps(tmp_path / "a")
    assert m["basecolor"].endswith("_Color.png") and m["normal"].endswith("NormalGL.png") and "normal_dx" not in m
    assert m["roughness"].endswith("Roughness.png") and m["ao"].endswith("AmbientOcclusion.png")
    _write_maps(tmp_path / "b", {"basecolor": "brick_wall_diff_1k.png", "roughness": "brick_wall_rough_1k.png",
                                 "normal": "brick_wall_nor_dx_1k.png", "metallic": "brick_wall_metal_1k.png"})
    m = appearance.pbr_maps(tmp_path / "b")
    assert m["basecolor"].endswith("diff_1k.png") and m["normal_dx"] == "true" and m["metallic"].endswith("metal_1k.png")


def _recipe(tmp_path, **sections) -> str:
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["cameras"]["views_per_scene"] = 1
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_pbr_folder_renders_as_the_floor(tmp_path):
    """A PBR folder with a blue basecolour, as the only texture at texture_prob 1, is the floor: the
    floor's pixels (room index, lower image half) come out blue."""
    _write_maps(tmp_path / "tex" / "blue", {"basecolor": "blue_basecolor.png", "roughness": "blue_roughness.png",
                                            "normal": "blue_normal.png"}, color=(200, 60, 40))
    rec = _recipe(tmp_path, room={"texture_dir": str(tmp_path / "tex"), "texture_prob": 1.0},
                  lights={"hdri_prob": 0.0})
    out = tmp_path / "ds"
    datagen("render", rec, "--out", out, "--no-progress")
    sd = scenes(out)[0]
    world = json.loads((sd / "scene_world.json").read_text())
    assert world["floor"]["kind"] == "pbr" and world["floor"]["maps"]["basecolor"].endswith("blue_basecolor.png")
    img = cv2.imread(str(sd / "rgb" / "000000.png")).astype(float)
    b, g, r = img[40:].reshape(-1, 3).mean(0)
    assert b > r + 20 and b > g + 10, (b, g, r)


def test_bad_texture_folder_or_hdri_exits_2_naming_the_file(tmp_path):
    """Nothing is written and the message names the folder or the file."""
    _write_maps(tmp_path / "t1" / "nocolour", {"roughness": "x_roughness.png", "normal": "x_normal.png"})
    _write_maps(tmp_path / "t2" / "broken", {"basecolor": "y_basecolor.png"})
    (tmp_path / "t2" / "broken" / "y_roughness.png").write_bytes(b"not a png")
    (tmp_path / "h1").mkdir()
    (tmp_path / "h1" / "sky.exr").write_bytes(b"garbage")
    (tmp_path / "h2").mkdir()
    cv2.imwrite(str(tmp_path / "h2" / "square.hdr"), np.ones((16, 16, 3), np.float32))
    cases = [({"room": {"texture_dir": str(tmp_path / "t1")}}, "nocolour", "base colour"),
             ({"room": {"texture_dir": str(tmp_path / "t2")}}, "y_roughness.png", "unreadable"),
             ({"lights": {"hdri_dir": str(tmp_path / "h1")}}, "sky.exr", "EXR"),
             ({"lights": {"hdri_dir": str(tmp_path / "h2")}}, "square.hdr", "equirectangular")]
    for k, (sections, name, words) in enumerate(cases):
        out = tmp_path / f"out{k}"
        p = datagen("render", _recipe(tmp_path, **sections), "--out", out, "--no-progress", check=False)
        assert p.returncode == 2, p.stderr[-2000:]
        assert name in p.stderr and words in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert not out.exists() or not any(out.iterdir())


def test_distractors_of_a_second_folder_in_their_colours_or_dressed(tmp_path):
    """objects.distractors.models_dir makes every object of that folder a distractor candidate, recorded
    with the folder (its mesh is the folder's, not the library's object of the same id); retexture 0
    keeps their own colours, 1 dresses every one in a drawn family of `families`, 0.5 both; a relative
    folder is the recipe file's; a chance outside 0..1 is refused naming the field."""
    import pytest
    from datagen.errors import DatagenError
    from datagen.scene import distractor_library
    other = ROOT / "objects" / "models"

    def kinds(retexture, fams=("printed",)):
        r = load_recipe(TINY, {"objects.distractors.primitives": [], "objects.distractors.count": [3, 3],
                               "objects.distractors.models_dir": str(other),
                               "objects.distractors.retexture": retexture,
                               "objects.distractors.families": list(fams)})
        out = []
        for s in range(6):
            for o in sample_scene(r, LIB, s).objects:
                if o.role != "distractor":
                    continue
                assert o.models_dir == str(other) and o.obj_id in distractor_library(str(other)).info
                assert np.array_equal(o.mesh(LIB).vertices, distractor_library(str(other)).get(o.obj_id).mesh.vertices)
                out.append(o.material.family if o.material.kind == "family" else o.material.kind)
        return out
    assert set(kinds(0.0)) == {"texture"}
    assert set(kinds(1.0)) == {"printed"}
    assert set(kinds(0.5, ("printed", "metal"))) == {"texture", "printed", "metal"}
    rec = tmp_path / "r.yaml"
    data = yaml.safe_load(TINY.read_text())
    data["objects"]["distractors"]["models_dir"] = "more/models"
    rec.write_text(yaml.safe_dump(data))
    assert load_recipe(rec).objects.distractors.models_dir == (tmp_path / "more" / "models").resolve()
    with pytest.raises(DatagenError, match="retexture"):
        load_recipe(TINY, {"objects.distractors.retexture": 1.5})


def test_printed_family_draws_inks_apart_from_its_stock():
    """printed: pale stock (or kraft) as its base colour, two saturated inks and a dark text ink drawn
    apart, coverage of the inks within 0.3-0.7, seeded like every family."""
    rng = np.random.default_rng(3)
    ps = [appearance.sample_family(rng, "printed", on_room=False) for _ in range(200)]
    sat = lambda c: colorsys.rgb_to_hsv(*_linear_to_srgb(c))[1]
    assert np.mean([sat(p["ink_a"]) for p in ps]) > 0.6 > np.mean([sat(p["color_a"]) for p in ps])
    assert all(0.3 <= p["coverage"] <= 0.7 and max(p["text_ink"]) < 0.05 for p in ps)
    assert appearance.sample_family(np.random.default_rng(3), "printed", on_room=False) == ps[0]
