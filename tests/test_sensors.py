"""Depth-sensor models: the noise they claim on planes the tests make, and twins that share it."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

from datagen.geometry import Intrinsics
from datagen.recipe import SensorCfg
from datagen.sensors import kinect_azure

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


@pytest.fixture(scope="module")
def sensor_dataset(tmp_path_factory):
    """One tiny scene (2 views, 160x120) rendered with sensor.depth: kinect_azure."""
    root = tmp_path_factory.mktemp("sensor")
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=1)
    data["sensor"] = {"depth": "kinect_azure"}
    rec = root / "recipe.yaml"
    rec.write_text(yaml.safe_dump(data))
    out = root / "ds"
    datagen("render", rec, "--out", out, "--resolution", "160x120", "--no-progress")
    return out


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
