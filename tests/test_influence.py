"""The marker twins' influence region: the shadow geometry against brute-force ray tests, the
render borders, and influence twins rendered by Cycles against full twins of the same seed."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from conftest import TINY, datagen
from datagen.markers.influence import (Light, boxes_mask, footprint, influence_region, region_boxes, surface_points,
                                      view_region)
from helpers import scenes

K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
PLANE = np.full((120, 160), 1000.0)  # a wall 1 m in front of the camera


def _segment_hits_sphere(P, L, c, r):
    """Brute force: does the segment P -> L (N x 3 each) pass within r of c?"""
    d = L - P
    s = np.clip(np.einsum("ij,ij->i", c - P, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    return np.linalg.norm(P + s[:, None] * d - c, axis=1) <= r


def test_point_light_shadow_is_exactly_the_points_that_see_the_light_through_the_marker():
    c, r = np.array([0.0, 0.0, 900.0]), 10.0
    light = Light(np.array([-400.0, 0.0, 500.0]), 0.0)
    got = influence_region(PLANE, K, c[None], [r], [light], reach=0, pad=0, margin=0, slack_radii=0)
    P = surface_points(PLANE, K).reshape(-1, 3)
    want = _segment_hits_sphere(P, np.broadcast_to(light.center, P.shape), c, r).reshape(PLANE.shape)
    assert want.sum() > 50
    assert (got != want).sum() <= 0.02 * want.sum()  # only pixels on the shadow's edge may differ
    # the shadow falls 100 mm beside the marker (L + 1.25 (c - L) meets the wall): 50 px from its image
    assert got[60, 80 + 50] and not got[60, 80] and not got[60, 80 - 50]


def test_area_lights_shadow_contains_every_point_that_sees_part_of_it_through_the_marker():
    rng = np.random.default_rng(1)
    c, r = np.array([30.0, -240.0, 850.0]), 12.0  # its shadow lands at y ~ +100 on the wall
    center, normal, half = np.array([0.0, -600.0, 700.0]), np.array([0.0, 1.0, 0.0]), (150.0, 100.0)
    light = Light(center, float(np.hypot(*half)), normal)  # a panel facing +y, bounded by its circle
    got = influence_region(PLANE, K, c[None], [r], [light], reach=0, pad=0, margin=0, slack_radii=0)
    P = surface_points(PLANE, K).reshape(-1, 3)
    brute = np.zeros(len(P), bool)
    for _ in range(300):  # points of the panel (its plane is y = -600)
        q = center + np.array([rng.uniform(-half[0], half[0]), 0.0, rng.uniform(-half[1], half[1])])
        brute |= _segment_hits_sphere(P, np.broadcast_to(q, P.shape), c, r)
    brute = brute.reshape(PLANE.shape)
    assert brute.sum() > 100
    assert not (brute & ~got).any(), "a pixel that sees part of the panel through the marker is outside"
    assert got.sum() < 2 * brute.sum(), "the bound on the panel is far too loose"
    # the panel lights only its front side: behind it (y < -600 here: none of the wall) nothing, and
    # a marker beyond the point (between the wall and nothing) casts no shadow
    behind = influence_region(PLANE, K, np.array([[0.0, 0.0, 1100.0]]), [r], [light], reach=0, pad=0)
    assert not behind.any()


def test_neighbourhood_and_silhouette_are_in_the_region():
    c, r = np.array([0.0, 0.0, 990.0]), 5.0
    sil = np.zeros(PLANE.shape, bool)
    sil[58:63, 78:83] = True
    got = influence_region(PLANE, K, c[None], [r], [], silhouette=sil, reach=4, pad=0, slack_radii=0)
    P = surface_points(PLANE, K)
    assert np.array_equal(got, sil | (np.linalg.norm(P - c, axis=-1) < 4 * r))
    assert not influence_region(PLANE, K, np.zeros((0, 3)), [], []).any()


def test_a_pixels_footprint_reaches_its_farthest_neighbour():
    """Grazing surfaces and rims hide between pixel centres: each point counts with the distance to
    its farthest neighbour's point (capped), so a shadow falling there is not missed."""
    d = PLANE.copy()
    d[:, 80:] = 1010.0  # a 10 mm step
    P = surface_points(d, K)
    fp = footprint(P, d > 0, cap=50.0)
    assert fp[60, 40] == pytest.approx(2 * np.sqrt(2), rel=1e-4)  # the diagonal neighbour, 2 mm pixels
    assert 10.0 < fp[60, 79] < 10.5 and 10.0 < fp[60, 80] < 10.5
    assert footprint(P, d > 0, cap=5.0)[60, 79] == 5.0
    assert footprint(P, np.zeros_like(d, bool), cap=5.0).max() == 0


def test_region_boxes_split_far_parts_and_merge_near_ones():
    m = np.zeros((120, 160), bool)
    m[10:20, 10:20] = m[100:110, 140:150] = True
    assert region_boxes(m, overhead_px=50, margin_px=0) == [(10, 10, 20, 20), (140, 100, 150, 110)]
    assert region_boxes(m, overhead_px=1e5, margin_px=0) == [(10, 10, 150, 110)]  # one render is cheaper
    assert region_boxes(m, overhead_px=50, margin_px=4) == [(6, 6, 24, 24), (136, 96, 154, 114)]  # 4 px kept around
    m[:] = False
    m[10:20, 10:20] = m[10:20, 24:30] = True
    assert region_boxes(m, overhead_px=50, margin_px=0) == [(10, 10, 30, 20)]
    assert region_boxes(np.zeros((8, 8), bool)) == []
    assert boxes_mask(region_boxes(m, 50), m.shape)[m].all()


def test_region_boxes_cut_a_region_where_one_box_would_render_mostly_nothing():
    """Two discs on a diagonal and an L: the guillotine cover renders far fewer pixels than their
    bounding boxes, covers every pixel, and the cuts follow the cost (a dearer render: fewer boxes)."""
    yy, xx = np.mgrid[:240, :320]
    m = ((yy - 60) ** 2 + (xx - 60) ** 2 < 40 ** 2) | ((yy - 150) ** 2 + (xx - 130) ** 2 < 40 ** 2)
    m[200:230, 10:300] = m[10:230, 280:300] = True
    boxes = region_boxes(m, overhead_px=0.01 * m.size, margin_px=0)
    assert boxes_mask(boxes, m.shape)[m].all()
    covered = sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in boxes)
    x, y = np.flatnonzero(m.any(0)), np.flatnonzero(m.any(1))
    assert covered < 0.5 * (x[-1] + 1 - x[0]) * (y[-1] + 1 - y[0])
    assert covered < 1.6 * m.sum()
    fewer = region_boxes(m, overhead_px=0.2 * m.size, margin_px=0)
    assert len(fewer) < len(boxes) and boxes_mask(fewer, m.shape)[m].all()
    assert region_boxes(np.ones((30, 40), bool)) == [(0, 0, 40, 30)]


# ---- Cycles: influence twins against full twins of the same seed

def _twin_pair(root, data: dict):
    """The recipe `data` rendered at 160x120 with influence twins and with full twins."""
    recipe = root / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(data))
    out = {}
    for mode in ("influence", "full"):
        out[mode] = root / mode
        datagen("render", recipe, "--out", out[mode], "--resolution", "160x120", "--twins", mode, "--no-progress")
    return out["influence"], out["full"]


@pytest.fixture(scope="module")
def far_shadow_pair(tmp_path_factory):
    """One tiny scene, 2 views, a point light low and to the side (shadows land far from their
    markers) and a dim ceiling panel, rendered with influence and with full twins."""
    root = tmp_path_factory.mktemp("influence")
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["room"] = {"size_mm": [1600, 1600, 900]}
    data["lights"] = {"ceiling_strength": [0.4, 0.4], "point_strength_w": [120, 120],
                      "point_height_mm": [350, 350], "point_radius_mm": [550, 550]}
    data["render"]["samples"] = 32  # one path's change stays below 8/255 in a pixel
    return _twin_pair(root, data)


def test_influence_twins_keep_labels_and_marker_truth_byte_identical(far_shadow_pair):
    inf, full = far_shadow_pair
    skip = ("rgb_marker", "rgb_markeraug")
    files = sorted(p.relative_to(inf) for p in inf.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(full) for p in full.rglob("*") if p.is_file())
    compared = 0
    for f in files:
        # the content record hashes the twin images too, which differ inside the regions by design
        if (len(f.parts) > 1 and f.parts[-2] in skip) or f.name in ("scene_timings.json", "scene_twins.json", "recipe.yaml",
                                                                   ".content.datagen.json") \
                or f.name.startswith("contact_sheet"):
            continue
        assert (inf / f).read_bytes() == (full / f).read_bytes(), f
        compared += 1
    assert compared > 30


def test_influence_twins_equal_full_twins_wherever_a_marker_changes_the_image(far_shadow_pair):
    inf, full = far_shadow_pair
    far = 0
    for sd in scenes(inf):
        twins = json.loads((sd / "scene_twins.json").read_text())
        assert twins["mode"] == "influence"
        for im_key, per_variant in twins["boxes"].items():
            im = int(im_key)
            for v, boxes in per_variant.items():
                name = f"{im:06d}.png"
                a = cv2.imread(str(sd / f"rgb_{v}" / name)).astype(int)
                b = cv2.imread(str(full / "train_pbr" / sd.name / f"rgb_{v}" / name)).astype(int)
                plain = cv2.imread(str(sd / "rgb" / name)).astype(int)
                inside = boxes_mask(boxes, a.shape[:2])
                assert np.array_equal(a[inside], b[inside]), "the render border reproduces the full twin"
                assert np.array_equal(a[~inside], plain[~inside])
                region = view_region(sd, im, v)
                assert inside[region].all(), "the render borders cover the region"
                changed = np.abs(b - plain).max(-1) > 8
                assert changed.any()
                assert not (changed & ~region).any(), (
                    f"{sd.name}/{im} {v}: {(changed & ~region).sum()} pixels changed by the marker lie outside")
                sil = cv2.imread(str(sd / f"mask_{v}" / name), cv2.IMREAD_UNCHANGED) > 0
                dist = cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, 3)
                far += int((changed & (dist > 12)).sum())
    assert far > 0, "no shadow landed away from its marker: the scene does not test the shadow region"


# ---- denoised twins: composited from their noisy borders, then denoised whole

@pytest.fixture(scope="module")
def denoised_pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("denoised")
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["render"]["denoiser"] = "oidn"
    recipe = root / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(data))
    out = {}
    for mode in ("influence", "full"):
        out[mode] = root / mode
        datagen("render", recipe, "--out", out[mode], "--twins", mode, "--no-progress")
    return out["influence"], out["full"]


def test_denoised_influence_twins_agree_with_denoised_full_twins(denoised_pair):
    """The bound `make bench` checks, on denoised twins: the denoiser sees the same composited frame,
    so only the few noisy pixels that differ outside the borders can move a pixel, inside or out."""
    from datagen.bench import twin_bound
    inf, full = denoised_pair
    b = twin_bound(inf, full)
    assert b["denoised"] and b["twins"] == 4
    assert b["meets_bound"], b
    assert b["max_abs_diff_inside"] <= 2 and b["max_abs_diff_outside"] <= 2, b
    for sd in scenes(inf):
        timings = json.loads((sd / "scene_timings.json").read_text())
        assert timings["denoise"] > 0


def test_denoising_the_passes_is_cycles_own_denoiser(denoised_pair, tmp_path):
    """The compositor's OIDN on a full frame's passes writes the bytes Cycles' built-in OIDN writes
    (same guides, prefilter, quality and view transform; both prefilters) up to the view transform's rounding, and it
    removes noise. Under Standard (randomised style) they were byte-identical; under AgX (realistic)
    1 of 14,400 values differs, by 1/255: the bound allows 1/255 on 0.1 % of the values."""
    inf, _ = denoised_pair
    code = f"""
import numpy as np, sys
from datagen.objects import ObjectLibrary
from datagen.recipe import load_recipe
from datagen.render.blender import BlenderScene
from datagen.render.runner import resolve_intrinsics
from datagen.geometry import look_at_cv
from datagen.scene import sample_scene
R = load_recipe({str(inf / 'recipe.yaml')!r})
lib = ObjectLibrary(R.objects.models_dir)
bs = BlenderScene(lib, resolve_intrinsics(R))
bs.build(sample_scene(R, lib, 0, "train_pbr", R.render.seed))
bs.set_camera(look_at_cv(np.array([450.0, -300.0, 500.0]), np.zeros(3)))
out = {{}}
for pf in ("fast", "accurate"):  # render.denoise_prefilter: the guides as rendered, or denoised first
    cfg = R.render.model_copy(update={{"denoise_prefilter": pf}})
    out["own_" + pf], _ = bs.render_beauty(cfg, 3)
    passes, _ = bs.render_passes(cfg, 3)
    out["ours_" + pf], _ = bs.denoise(passes, prefilter=pf)
noisy, _ = bs.render_beauty(R.render.model_copy(update={{"denoiser": "none"}}), 3)
np.savez({str(tmp_path / 'd.npz')!r}, noisy=noisy, **out)
"""
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-3000:]
    d = np.load(tmp_path / "d.npz")

    def roughness(x):
        return np.abs(cv2.Laplacian(x.astype(np.float64).mean(-1), cv2.CV_64F)).mean()
    for pf in ("fast", "accurate"):
        diff = np.abs(d["ours_" + pf].astype(int) - d["own_" + pf])
        assert diff.max() <= 1 and (diff > 0).mean() <= 0.001, (pf, diff.max(), (diff > 0).mean())
        assert roughness(d["ours_" + pf]) < 0.8 * roughness(d["noisy"]), pf
    assert not np.array_equal(d["ours_fast"], d["ours_accurate"])  # the field reaches the denoiser


# ---- HDRI light: the map's sun casts marker shadows like a distant light

@pytest.fixture(scope="module")
def hdri_sun_pair(tmp_path_factory):
    """One tiny open scene lit by sunrise.exr alone (one sun with 57 % of the map's light, low in the
    sky: long shadows), 2 views, influence and full twins."""
    import shutil

    from datagen.appearance import hdri_files
    root = tmp_path_factory.mktemp("hdri_sun")
    (root / "maps").mkdir()
    shutil.copy([f for f in hdri_files(None) if f.endswith("sunrise.exr")][0], root / "maps")
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["lights"] = {"hdri_prob": 1.0, "ceiling_prob": 0.0, "point_prob": 0.0, "hdri_dir": str(root / "maps"),
                      "hdri_strength": [1.5, 1.5]}
    data["render"]["samples"] = 32
    return _twin_pair(root, data)


def test_hdri_twins_keep_labels_and_meet_the_bound(hdri_sun_pair):
    """Under an HDRI the influence twins keep every label byte-identical to full twins, meet the twins
    bound (outside the borders mean <= 0.1/255, 99.99th percentile <= 4/255, no blob > 4 px above
    8/255; inside identical), the pixels a marker changes by more than 8/255 lie in the region but for
    isolated single pixels, and some lie more than 12 px from the marker: the sun's shadows are in the
    test. The single pixels are one path each: a camera-seen point's light sample toward the bright
    sky that the marker blocks moves a pixel by up to 13/255 at 32 samples. Markers cast no shadow from
    a path's later vertices (their material), which once doubled such pixels: above 4/255 outside the
    region, 22 in these 4 twins with those shadows, 9 without (measured)."""
    from datagen.bench import twin_bound
    inf, full = hdri_sun_pair
    for f in sorted(p.relative_to(inf) for p in inf.rglob("*") if p.is_file()):
        if f.name.endswith(".json") and f.name not in ("scene_timings.json", "scene_twins.json", ".content.datagen.json"):
            assert (inf / f).read_bytes() == (full / f).read_bytes(), f
    b = twin_bound(inf, full)
    assert b["meets_bound"], b
    far = outside = 0
    for sd in scenes(inf):
        world = json.loads((sd / "scene_world.json").read_text())
        assert world["hdri"] and not world["ceiling_on"] and not world["point_on"]
        for im_key in json.loads((sd / "scene_twins.json").read_text())["boxes"]:
            im = int(im_key)
            for v in ("marker", "markeraug"):
                name = f"{im:06d}.png"
                b_ = cv2.imread(str(full / "train_pbr" / sd.name / f"rgb_{v}" / name)).astype(int)
                plain = cv2.imread(str(sd / "rgb" / name)).astype(int)
                changed = np.abs(b_ - plain).max(-1) > 8
                region = view_region(sd, im, v)
                out = (changed & ~region).astype(np.uint8)
                k, _, st, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
                assert k == 1 or st[1:, 4].max() == 1, f"{sd.name}/{im} {v}: a blob outside the region"
                assert out.sum() <= 5, f"{sd.name}/{im} {v}: {out.sum()} px outside the region"
                outside += int(((np.abs(b_ - plain).max(-1) > 4) & ~region).sum())
                sil = cv2.imread(str(sd / f"mask_{v}" / name), cv2.IMREAD_UNCHANGED) > 0
                dist = cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, 3)
                far += int((changed & region & (dist > 12)).sum())
    assert outside <= 14, f"{outside} px changed by more than 4/255 outside the region"
    assert far > 0, "no marker shadow landed away from its marker"
