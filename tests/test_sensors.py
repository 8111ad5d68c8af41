"""Sensor models: the noise the depth and colour cameras claim, on images the tests make, and twins
that share it."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

from datagen.geometry import Intrinsics
from datagen.recipe import RgbSensorCfg, SensorCfg
from datagen.sensors import (CameraDraw, blur_kernel, coc_px, compress, draw_camera, expose, kinect_azure, sensor_depth,
                             stereo_disparities)

from conftest import TINY, datagen
from helpers import scenes

INTR = Intrinsics.from_fov(60.0, 200, 200)
GREY = np.full((200, 200, 3), 128, np.uint8)


def _plane(z0_mm: float, tilt_deg: float = 0.0) -> np.ndarray:
    """Z-depth of a plane through (0, 0, z0) turned by `tilt_deg` about the camera's x axis."""
    K = INTR.K
    v = (np.arange(200) - K[1, 2]) / K[1, 1]
    t = np.tan(np.radians(tilt_deg))
    den = 1 - v * t  # points (x, y, z) with z = z0 + y tan(tilt), y = v z
    z = np.where(den > 0.05, z0_mm / np.maximum(den, 0.05), 0.0)
    return np.repeat(z[:, None], 200, 1)


def test_axial_noise_follows_the_distance_law():
    """sigma(z) = a + b z + c z^2: on a fronto-parallel plane (the lateral shift changes nothing) the
    measured sigma over 40,000 pixels is within 5 % of it at 0.4, 1 and 3 m (the standard error of a
    sample sigma here is 0.35 %)."""
    cfg = SensorCfg(depth="kinect_azure")
    for z0, want in ((400.0, 0.5 + 0.233 * 0.4 + 0.267 * 0.16), (1000.0, 1.0), (3000.0, 3.602)):
        d = kinect_azure(np.full((200, 200), z0), GREY, INTR.K, 3, cfg)
        assert (d > 0).all()
        assert abs((d - z0).std() / want - 1) < 0.05, (z0, (d - z0).std(), want)
        assert abs((d - z0).mean()) < 0.05 * want


def test_holes_on_dark_grazing_and_out_of_range_surfaces():
    cfg = SensorCfg(depth="kinect_azure")
    dark = GREY.copy()
    dark[:, :100] = 5
    d = kinect_azure(np.full((200, 200), 800.0), dark, INTR.K, 0, cfg)
    assert (d[:, :99] == 0).all() and (d[:, 101:] > 0).all()
    assert (kinect_azure(_plane(800.0, 86.0), GREY, INTR.K, 0, cfg)[95:105, 5:-5] == 0).all()  # 84-88 deg off
    assert (kinect_azure(_plane(800.0, 45.0), GREY, INTR.K, 0, cfg)[5:-5, 5:-5] > 0).all()
    assert (kinect_azure(np.full((200, 200), 200.0), GREY, INTR.K, 0, cfg) == 0).all()
    exact = np.full((200, 200), 800.0)
    exact[50:60, 50:60] = 0
    assert (kinect_azure(exact, GREY, INTR.K, 0, cfg)[51:59, 51:59] == 0).all()


def test_lateral_shift_moves_edges_by_about_its_sigma():
    """A depth step: its two edge columns are grazing (no depth, unless shifted off them), and a pixel
    beside them reads one
    with P(shift > 0.5 px) = 2.3 % at sigma 0.25 px: measured on 4,000 pixels (standard error 0.24 %)
    within a third of it. Seeded: the same seed gives the same image, another seed another."""
    cfg = SensorCfg(depth="kinect_azure", axial_sigma_mm=(0.0, 0.0, 0.0))
    exact = np.full((2000, 200), 800.0)
    exact[:, 100:] = 900.0
    grey = np.full((2000, 200, 3), 128, np.uint8)
    K = np.array([[2000.0, 0, 99.5], [0, 2000.0, 999.5], [0, 0, 1]])  # every ray within 27 deg of the axis
    d = kinect_azure(exact, grey, K, 5, cfg)[2:-2]  # border rows have no normal: never grazing
    assert (d[:, 99:101] == 0).mean() > 0.95 and (d[:, :97] == 800).all() and (d[:, 103:] == 900).all()
    frac = (d[:, [98, 101]] == 0).mean()
    assert abs(frac / 0.0228 - 1) < 0.34, frac
    assert np.array_equal(d, kinect_azure(exact, grey, K, 5, cfg)[2:-2])
    assert not np.array_equal(d, kinect_azure(exact, grey, K, 6, cfg)[2:-2])


# ---- the colour camera (numpy)

def _draw(**kw) -> CameraDraw:
    base = dict(exposure_ev=0.0, wb_gains=(1.0, 1.0, 1.0), full_well_e=5000.0, read_noise_e=4.0, blur_px=0.0,
                blur_deg=0.0, fstop=None, jpeg_quality=None, noise_seed=11)
    return CameraDraw(**{**base, **kw})


def test_sensor_noise_is_poisson_gaussian_in_linear_light():
    """On flat linear images the recorded variance is x / e + (r / e)^2 (shot noise of e electrons at
    1.0, read noise r): within 5 % at four levels over 40,000 samples per channel (the standard error of
    a sample variance here is 0.7 %; measured over 20 fields: -2.4 to +1.9 %, the clip at 0 taking 1-2 %
    at the lowest level); the mean is the exposed light, 2^ev times the white-balance gain, within 4
    standard errors (measured: at most 2.6). Seeded, so the figures are the same on any machine."""
    gain = 2 ** 0.5 * np.array([1.05, 1.0, 0.9])
    for seed, x in enumerate((0.002, 0.05, 0.3, 0.8)):  # a noise field of its own per level
        d = _draw(exposure_ev=0.5, wb_gains=(1.05, 1.0, 0.9), noise_seed=seed)
        out = expose(np.full((200, 200, 3), x, np.float32), d).astype(np.float64)
        for c in range(3):
            mu = x * gain[c]
            want = mu / 5000.0 + (4.0 / 5000.0) ** 2
            got = out[..., c].var()
            assert abs(got / want - 1) < 0.05, (x, c, got, want)
            assert abs(out[..., c].mean() - mu) < 4 * np.sqrt(want / 40000), (x, c)


def _blocks(mask: np.ndarray, n: int = 16) -> np.ndarray:
    """The JPEG blocks (n x n from the top-left corner: 16 with 4:2:0 chroma) holding a pixel of `mask`,
    and the 1 px around them that the decoder's chroma upsampling blends across a block's edge."""
    out = np.zeros_like(mask)
    for y, x in zip(*np.nonzero(mask)):
        out[max(y // n * n - 1, 0):(y // n + 1) * n + 1, max(x // n * n - 1, 0):(x // n + 1) * n + 1] = True
    return out


def test_equal_light_gives_equal_pixels_and_the_streak_and_jpeg_stay_local():
    """Two linear images that differ in one pixel: after the camera (1.9 px streak, JPEG q 85) they are
    byte-identical outside the JPEG blocks within the streak's reach of that pixel (16x16, and the 1 px
    the decoder blends across their edges), and differ inside; the same view seed gives the same image, another seed another."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0.05, 0.6, (64, 96, 3)).astype(np.float32)
    b = a.copy()
    b[30, 50] += 0.3
    d = _draw(blur_px=1.9, blur_deg=30.0, jpeg_quality=85)

    def shoot(x, draw):
        return compress(np.clip(np.sqrt(expose(x, draw)) * 255 + 0.5, 0, 255).astype(np.uint8), draw)  # any fixed curve

    ia, ib = shoot(a, d), shoot(b, d)
    assert np.array_equal(ia, shoot(a, d))
    assert not np.array_equal(ia, shoot(a, _draw(blur_px=1.9, blur_deg=30.0, jpeg_quality=85, noise_seed=12)))
    reach = np.zeros((64, 96), bool)
    reach[28:32, 48:53] = True  # the streak: under 2 px from the pixel (rows 29-31 measured)
    blocks = _blocks(reach)
    assert blocks.sum() == 18 * 18  # one block and its decoder's 1 px spill
    diff = np.abs(ia.astype(int) - ib.astype(int)).max(-1) > 0
    assert diff[blocks].any() and not diff[~blocks].any()


def test_streak_kernel_and_circle_of_confusion():
    """The streak is a unit-sum line as long as asked (a horizontal 7 px streak spans 7-9 columns in one
    to three rows); a thin lens's circle of confusion is 0 at the focus and f^2 / (N (z_f - f)) on the
    sensor at infinity (f 25 mm, N 2, focus 500 mm: 0.658 mm, 26.3 px at 1000 px per focal length)."""
    assert blur_kernel(0.4, 0.0) is None
    k = blur_kernel(7.0, 0.0)
    assert abs(k.sum() - 1) < 1e-6
    cols, rows = (k.sum(0) > 0.01).sum(), (k.sum(1) > 0.01).sum()
    assert 7 <= cols <= 9 and 1 <= rows <= 3, k.round(3)
    assert coc_px(np.full((4, 4), 500.0), 500.0, 2.0, 25.0, 1000.0) == 0.0
    far = coc_px(np.full((4, 4), 1e9), 500.0, 2.0, 25.0, 1000.0)
    assert abs(far - 1000.0 * 12.5 / 475.0) < 1e-3


def test_camera_draws_are_seeded_and_effects_draw_independently():
    """A view's draw depends on its seed alone, and turning JPEG or defocus on changes no other field."""
    off = RgbSensorCfg(model="realistic")
    on = RgbSensorCfg(model="realistic", jpeg_quality=(70, 90), defocus_fstop=(2.0, 8.0))
    a, b = draw_camera(np.random.default_rng(5), off), draw_camera(np.random.default_rng(5), on)
    assert a.jpeg_quality is None and a.fstop is None and 70 <= b.jpeg_quality <= 90 and 2 <= b.fstop <= 8
    for f in ("exposure_ev", "wb_gains", "full_well_e", "read_noise_e", "blur_px", "blur_deg", "noise_seed"):
        assert getattr(a, f) == getattr(b, f), f
    assert draw_camera(np.random.default_rng(5), off) == a != draw_camera(np.random.default_rng(6), off)


# ---- renders

CAMERA = {"model": "realistic", "motion_blur_px": [1.0, 2.0], "defocus_fstop": [1.4, 2.0], "jpeg_quality": [80, 90]}


def _render(root, name: str, sensor: dict, *flags):
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["sensor"] = sensor
    rec = root / f"{name}.yaml"
    rec.write_text(yaml.safe_dump(data))
    out = root / name
    datagen("render", rec, "--out", out, "--resolution", "160x120", "--no-progress", *flags)
    return out


@pytest.fixture(scope="module")
def sensor_dataset(tmp_path_factory):
    """One tiny scene (2 views, 160x120) rendered with sensor.depth: kinect_azure and a realistic colour
    camera (noise, exposure and white-balance error, streaks, defocus at f/1.4-2, JPEG)."""
    return _render(tmp_path_factory.mktemp("sensor"), "ds", {"depth": "kinect_azure", "rgb": CAMERA})


def _read(sd, d, n):
    return cv2.imread(str(sd / d / n), cv2.IMREAD_UNCHANGED).astype(np.int64)


def test_twins_share_the_sensor_noise_except_near_their_markers(sensor_dataset):
    """depth_sensor*/ of the three twins are identical wherever neither the exact depth nor the image
    differ within 2 px (the lateral shift reaches 2 px with probability ~1e-9 per pixel at 0.25 px
    sigma); they do differ at the markers, and the noisy depth is not the exact one."""
    sd = scenes(sensor_dataset)[0]
    differ_at_markers = 0
    for p in sorted((sd / "depth").iterdir()):
        exact, noisy = _read(sd, "depth", p.name), _read(sd, "depth_sensor", p.name)
        ok = (exact > 0) & (noisy > 0)
        assert ok.mean() > 0.5 and np.abs(noisy - exact)[ok].std() > 0
        rgb = _read(sd, "rgb", p.name)
        for v in ("marker", "markeraug"):
            changed = (_read(sd, f"depth_{v}", p.name) != exact) | (np.abs(_read(sd, f"rgb_{v}", p.name) - rgb).max(-1) > 0)
            near = cv2.dilate(changed.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            twin = _read(sd, f"depth_sensor_{v}", p.name)
            assert np.array_equal(twin[~near], noisy[~near]), (p.name, v)
            differ_at_markers += int((twin != noisy).sum())
    assert differ_at_markers > 0


def test_masks_against_the_sensor_depth(sensor_dataset):
    """`datagen masks --depth sensor` tests visibility against depth_sensor_marker/ as on a real capture:
    its M0 is the exact-depth M0 up to a few edge pixels (noise of ~0.6 mm is well inside the 3 mm
    tolerance; holes keep a pixel; a lateral shift onto an occluder drops one): IoU >= 0.8. Without
    sensor depth the option exits 2 naming the folder."""
    sd = scenes(sensor_dataset)[0]
    datagen("masks", sensor_dataset, "--variant", "marker", "--no-progress")
    exact = {p.name: cv2.imread(str(p), cv2.IMREAD_UNCHANGED) > 0 for p in (sd / "mask_marker_proj").iterdir()
             if p.suffix == ".png"}
    datagen("masks", sensor_dataset, "--variant", "marker", "--depth", "sensor", "--no-progress")
    rec = json.loads((sensor_dataset / "masks.json").read_text())["train_pbr/marker"]
    assert rec["depth"] == "sensor" and rec["options"]["depth"] == "sensor"
    inter = union = 0
    for name, m in exact.items():
        s = cv2.imread(str(sd / "mask_marker_proj" / name), cv2.IMREAD_UNCHANGED) > 0
        inter += int((m & s).sum())
        union += int((m | s).sum())
    assert union > 0 and inter / union >= 0.8, inter / union
    plain = sensor_dataset.parent / "plain"
    shutil.copytree(sensor_dataset, plain)
    shutil.rmtree(scenes(plain)[0] / "depth_sensor_marker")
    p = datagen("masks", plain, "--variant", "marker", "--depth", "sensor", "--no-progress", check=False)
    assert p.returncode == 2 and "depth_sensor_marker" in p.stderr and "kinect_azure" in p.stderr, p.stderr


@pytest.fixture(scope="module")
def camera_renders(tmp_path_factory):
    """The scene of `sensor_dataset` with the ideal camera, with a realistic camera whose every effect is
    off (no auto white balance or exposure, exposure 0, gains 1, 10^7 electrons, no read noise, no streak), and with the full camera in
    full twins (the defocus reach of influence twins is checked against them)."""
    root = tmp_path_factory.mktemp("camera")
    null = {"model": "realistic", "exposure_ev": [0, 0], "white_balance": [1, 1], "full_well_e": [1e7, 1e7],
            "read_noise_e": [0, 0], "motion_blur_px": [0, 0], "auto_white_balance": False,
            "auto_exposure": False}
    return {"ideal": _render(root, "ideal", {"depth": "kinect_azure"}),
            "null": _render(root, "null", {"depth": "kinect_azure", "rgb": null}),
            "full": _render(root, "full", {"depth": "kinect_azure", "rgb": CAMERA}, "--twins", "full")}


def test_camera_model_keeps_labels_and_its_null_is_cycles_own_image(sensor_dataset, camera_renders):
    """The colour camera changes the images and nothing else: labels, masks, exact depth and marker truth
    are byte-identical to the ideal camera's. With every effect off its linear render goes through the
    scene's own tone curve (AgX) to within 1/255 of Cycles' 8-bit output (the noise left at 10^7
    electrons is 0.03 % of full scale), so the camera model starts from the light Cycles computed.
    Each view's draws are recorded in scene_sensor.json; the realistic images differ from the ideal."""
    ideal, null = scenes(camera_renders["ideal"])[0], scenes(camera_renders["null"])[0]
    real = scenes(sensor_dataset)[0]
    for f in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json", "scene_markers.json"):
        assert (real / f).read_bytes() == (ideal / f).read_bytes() == (null / f).read_bytes(), f
    for d in ("depth", "mask", "mask_visib", "mask_marker", "depth_marker", "mask_markeraug_id"):
        for p in sorted((ideal / d).iterdir()):
            assert (real / d / p.name).read_bytes() == p.read_bytes(), (d, p.name)
    assert not (ideal / "scene_sensor.json").exists()
    rec = json.loads((real / "scene_sensor.json").read_text())
    assert sorted(rec) == ["0", "1"] and all(r["fstop"] and r["jpeg_quality"] and r["focus_mm"] > 0 for r in rec.values())
    for r in rec.values():  # the grey-world gains of the markerless twin, times the drawn white-balance error
        assert r["awb_gains"][1] == 1.0 and 0.25 < r["awb_gains"][0] < 4 and r["awb_gains"] != [1.0, 1.0, 1.0]
        assert r["wb_gains"][0] != r["awb_gains"][0]
        # the metered exposure of the markerless twin, plus the drawn exposure error (|error| <= 0.5)
        assert -10 < r["metered_ev"] < 10 and abs(r["exposure_ev"] - r["metered_ev"]) <= 0.5
    for d in ("rgb", "rgb_marker", "rgb_markeraug"):
        for p in sorted((ideal / d).iterdir()):
            a, b = _read(ideal, d, p.name), _read(null, d, p.name)
            assert np.abs(a - b).max() <= 1, (d, p.name)
            assert np.abs(_read(real, d, p.name) - a).mean() > 2, (d, p.name)


def test_camera_twins_differ_only_near_their_markers_and_meet_the_twin_bound(sensor_dataset, camera_renders):
    """The three twins share the view's camera draw and noise field: outside the 16 px JPEG blocks within
    the streak's reach of the twin's render borders (and the decoder's 1 px spill) their images are
    byte-identical. Under defocus the
    influence twins still meet the twins bound against full twins (the borders grow by the largest
    circle of confusion), with labels byte-identical."""
    from datagen.bench import twin_bound
    from datagen.markers.influence import boxes_mask
    sd = scenes(sensor_dataset)[0]
    twins = json.loads((sd / "scene_twins.json").read_text())["boxes"]
    rec = json.loads((sd / "scene_sensor.json").read_text())
    compared = 0
    for im_key, per_variant in twins.items():
        name = f"{int(im_key):06d}.png"
        plain = _read(sd, "rgb", name)
        for v, boxes in per_variant.items():
            r = int(np.ceil(rec[im_key]["blur_px"])) + 1
            near = cv2.dilate(boxes_mask(boxes, plain.shape[:2]).astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8))
            blocks = _blocks(near > 0)
            twin = _read(sd, f"rgb_{v}", name)
            assert np.array_equal(twin[~blocks], plain[~blocks]), (name, v)
            assert (twin != plain).any()
            compared += int((~blocks).sum())
    assert compared > 0
    b = twin_bound(sensor_dataset, camera_renders["full"])
    assert b["meets_bound"] and b["twins"] == 4, b
    for f in ("scene_gt.json", "scene_markers.json", "scene_sensor.json"):
        assert (sd / f).read_bytes() == (scenes(camera_renders["full"])[0] / f).read_bytes(), f


# ---- stereo

def test_stereo_recovers_a_plane_from_a_rectified_pair():
    """A textured fronto-parallel plane seen by a rectified pair (the right image is the left moved by
    the disparity d = fx B / z): semi-global matching gives z within 1 % on 95 % of the pixels right of
    the band no disparity reaches (measured: every such pixel within 0.3 %), nothing in that band, and
    nothing for a plane beyond the working range."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (120, 200)).astype(np.float32), (0, 0), 1.2)
    cfg = SensorCfg(depth="stereo", range_mm=(250.0, 5000.0))
    K = np.array([[150.0, 0, 99.5], [0, 150.0, 59.5], [0, 0, 1]])
    for d in (10, 24):
        z = 150.0 * 50.0 / d
        left = np.repeat(np.clip(tex, 0, 255).astype(np.uint8)[..., None], 3, -1)
        right = np.roll(left, -d, axis=1)
        out = sensor_depth("stereo", None, left, K, 0, cfg, right)
        n = stereo_disparities(150.0, 50.0, 250.0, 200)
        core = out[10:-10, n + 10:-10]
        assert (np.abs(core - z) < 0.01 * z).mean() > 0.95, (d, np.median(core))
        assert (out[:, :n - 2] == 0).all()
        far = sensor_depth("stereo", None, left, K, 0, SensorCfg(depth="stereo", range_mm=(250.0, 500.0)), right)
        assert (far == 0).all() if z > 500 else (far > 0).any()


@pytest.fixture(scope="module")
def stereo_dataset(tmp_path_factory):
    return _render(tmp_path_factory.mktemp("stereo"), "st", {"depth": "stereo"})


def test_stereo_render_sees_the_targets_and_twins_differ_only_within_matching_reach(stereo_dataset):
    """With sensor.depth: stereo each twin is rendered from the right camera too (rgb_right*/). The stereo
    depth covers at least half of each target's visible pixels right of the band no disparity reaches
    (measured here: 76-99 %), with a median error under 5 % of the exact depth (measured 1.4-2.2 %; a
    quarter pixel of disparity is 1.7 % at 500 mm here). The twins' stereo depths are identical outside the
    pixels their images change (left, or right over the disparity range) grown by 10 px, but for under
    1 % of the image: semi-global matching carries a change along its paths past the block (measured
    0-0.34 %)."""
    from datagen.sensors import stereo_disparities
    sd = scenes(stereo_dataset)[0]
    K = np.array(json.loads((sd / "scene_camera.json").read_text())["0"]["cam_K"]).reshape(3, 3)
    n = stereo_disparities(K[0, 0], 50.0, 250.0, 160)
    for p in sorted((sd / "depth").iterdir()):
        exact, st = _read(sd, "depth", p.name), _read(sd, "depth_sensor", p.name)
        for m in sorted((sd / "mask_visib").glob(f"{p.stem}_*.png")):
            vis = cv2.imread(str(m), cv2.IMREAD_UNCHANGED) > 0
            vis[:, :n] = False  # the left band no disparity reaches
            if vis.sum() < 50:
                continue
            ok = vis & (st > 0)
            assert ok.sum() >= 0.5 * vis.sum(), (m.name, ok.sum() / vis.sum())
            assert np.median(np.abs(st - exact)[ok] / exact[ok]) < 0.05, m.name
        left, right = _read(sd, "rgb", p.name), _read(sd, "rgb_right", p.name)
        for v in ("marker", "markeraug"):
            cl = np.abs(_read(sd, f"rgb_{v}", p.name) - left).max(-1) > 0
            cr = np.abs(_read(sd, f"rgb_right_{v}", p.name) - right).max(-1) > 0
            k = np.zeros((1, 2 * n + 1), np.uint8)
            k[0, :n + 1] = 1  # left pixel x matches right pixels x - n .. x
            reach = (cv2.dilate(cr.astype(np.uint8), k, anchor=(n, 0)) > 0) | cl
            reach = cv2.dilate(reach.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
            differ = _read(sd, f"depth_sensor_{v}", p.name) != st
            assert differ.any() and (differ & ~reach).mean() < 0.01, (p.name, v, (differ & ~reach).mean())


def test_a_stereo_range_the_matcher_cannot_reach_is_refused_before_rendering(tmp_path):
    """At 160x120 (fx 150) a 100 mm baseline puts a surface at 100 mm at a disparity of 150 px, beyond the
    80 px half-width search (it would match falsely, not leave a hole): the render exits 2 naming the
    fields and the near range that works (150 x 100 / 80 = 188 mm), and writes nothing."""
    data = yaml.safe_load(TINY.read_text())
    data["sensor"] = {"depth": "stereo", "range_mm": [100, 5000], "stereo_baseline_mm": 100}
    rec = tmp_path / "r.yaml"
    rec.write_text(yaml.safe_dump(data))
    p = datagen("render", rec, "--out", tmp_path / "ds", "--resolution", "160x120", "--no-progress", check=False)
    assert p.returncode == 2 and "sensor.range_mm" in p.stderr and "sensor.stereo_baseline_mm" in p.stderr, p.stderr
    assert "188 mm or more" in p.stderr, p.stderr
    assert not (tmp_path / "ds").exists()


def test_grey_world_white_balance_undoes_a_colour_cast():
    """A scene lit by a warm light (linear R x1.4, B x0.6 against a neutral one) gets gains 1/1.4, 1,
    1/0.6 back, and the balanced draw multiplies them into its own white-balance error."""
    from datagen.sensors import balanced, grey_world
    rng = np.random.default_rng(0)
    neutral = rng.uniform(0.05, 0.5, (40, 60, 1)).repeat(3, -1).astype(np.float32)
    warm = neutral * np.array([1.4, 1.0, 0.6], np.float32)
    g = grey_world(warm)
    assert np.allclose(g, (1 / 1.4, 1.0, 1 / 0.6), rtol=1e-5), g
    assert np.allclose(np.asarray(warm).reshape(-1, 3).mean(0) * g, warm[..., 1].mean(), rtol=1e-5)
    d = balanced(_draw(wb_gains=(1.05, 1.0, 0.9)), g)
    assert np.allclose(d.wb_gains, (1.05 / 1.4, 1.0, 0.9 / 0.6))
    assert grey_world(np.zeros((4, 4, 3), np.float32)) == (1.0, 1.0, 1.0)


def test_metering_brings_the_mean_to_middle_grey_whatever_a_lamp_in_view_does():
    """A scene 2.5 stops under middle grey is metered +2.5 stops (with white-balance gains counted); a
    lamp filling 0.5 % of the frame at 1000x does not darken it (the top 1 % counts at the 99th
    percentile); a dark frame is left alone; the metered draw adds its own exposure error on top."""
    from datagen.sensors import metered, metered_ev
    rng = np.random.default_rng(1)
    img = rng.uniform(0.5, 1.5, (60, 80, 1)).repeat(3, -1).astype(np.float32)
    img *= np.float32(0.18 * 2 ** -2.5 / img[..., 0].mean())
    assert metered_ev(img, (1.0, 1.0, 1.0), 0.18) == pytest.approx(2.5, abs=0.02)
    assert metered_ev(img, (2.0, 2.0, 2.0), 0.18) == pytest.approx(1.5, abs=0.02)
    lamp = img.copy()
    lamp[:4, :6] = 1000.0 * img.max()  # 24 of 4800 pixels
    assert metered_ev(lamp, (1.0, 1.0, 1.0), 0.18) == pytest.approx(2.5, abs=0.05)
    assert metered_ev(np.zeros((4, 4, 3), np.float32), (1, 1, 1), 0.18) == 0.0
    assert metered(_draw(exposure_ev=0.3), 2.5).exposure_ev == pytest.approx(2.8)


def test_a_camera_render_from_before_auto_exposure_resumes_unmetered_only(sensor_dataset, tmp_path):
    """A realistic-camera recipe.yaml from before `sensor.rgb.auto_exposure` metered nothing: the recipe it
    was made with (no such field) resumes it as it was made, metering off (docs/render.md); asking for
    metering is refused by the field's name, and `auto_exposure: false` is accepted."""
    old = tmp_path / "old"
    shutil.copytree(sensor_dataset, old)
    body = yaml.safe_load((old / "recipe.yaml").read_text())
    assert body["sensor"]["rgb"].pop("auto_exposure") is True and body["sensor"]["rgb"].pop("exposure_target") == 0.18
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))

    def rerun(rgb):
        data = yaml.safe_load(TINY.read_text())
        data.update(scenes=1, sensor={"depth": "kinect_azure", "rgb": rgb})
        rec = tmp_path / "r.yaml"
        rec.write_text(yaml.safe_dump(data))
        return datagen("render", rec, "--out", old, "--resolution", "160x120", "--no-progress", check=False)
    written = (old / "recipe.yaml").read_bytes()
    p = rerun(CAMERA)
    assert p.returncode == 0 and "resuming as it was made (auto_exposure: false" in p.stderr, p.stderr
    assert (old / "recipe.yaml").read_bytes() == written
    p = rerun({**CAMERA, "auto_exposure": True})
    assert p.returncode == 2 and "sensor.rgb.auto_exposure" in p.stderr, p.stderr
    p = rerun({**CAMERA, "auto_exposure": False})
    assert p.returncode == 0, p.stderr
