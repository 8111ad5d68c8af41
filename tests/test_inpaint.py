"""Masks and inpainting on real tiny renders, the LaMa loader, and a real-style capture."""
from __future__ import annotations

import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from datagen.inpaint.fidelity import fidelity_report

from conftest import datagen
from helpers import read_mask, real_style as _real_style, scenes

pytestmark = pytest.mark.slow


def _tree_digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_masks_match_exact_marker_pixels(tiny_dataset_320, tmp_path):
    rep = fidelity_report(tiny_dataset_320, tmp_path / "fid", backends=("telea",), max_images=4)
    assert rep["m0_iou"]["markers"] >= 5
    assert rep["m0_iou"]["mean"] >= 0.9
    assert rep["m4_recall"] >= 0.99
    rec = json.loads((tiny_dataset_320 / "masks.json").read_text())["train_pbr/marker"]
    assert rec["dilations"] == [4, 8] and rec["element"] == "cross"
    for sd in scenes(tiny_dataset_320):
        for p in sorted((sd / "mask_marker_proj").iterdir()):
            m0 = read_mask(p)
            m4 = read_mask(sd / "mask_marker_d4" / p.name)
            m8 = read_mask(sd / "mask_marker_d8" / p.name)
            assert not (m0 & ~m4).any() and not (m4 & ~m8).any()


def test_fidelity_splits_the_markers_by_silhouette(tiny_dataset_320, tmp_path):
    """Per marker, inside its own M8: every visible marker lands in one group (counted here from the
    render's exact marker ids), these renders hold markers of both kinds, and removal beats the marker
    image in both."""
    rep = fidelity_report(tiny_dataset_320, tmp_path / "fid", backends=("telea",), max_images=4)
    by = rep["markers_by_silhouette"]
    assert set(by) == {"raw", "telea/4x", "telea/8x", "telea/paper", "telea/ring", "telea/feather"}
    n = {g: by["raw"][g]["markers"] for g in ("across", "inside")}
    assert n["across"] >= 1 and n["inside"] >= 1, n
    for g in n:
        assert by["telea/feather"][g]["psnr"] > by["raw"][g]["psnr"], g  # measured +1.3 / +1.5 dB
    visible = 0
    for row in rep["per_image"]:
        scene, im = row["image"].split("/")
        ids = cv2.imread(str(tiny_dataset_320 / "train_pbr" / scene / "mask_marker_id" / f"{im}.png"), cv2.IMREAD_UNCHANGED)
        visible += len(np.unique(ids[ids > 0]))
    assert abs(n["across"] + n["inside"] - visible) <= max(1, visible // 10), (n, visible)
    assert "across a silhouette" in (tmp_path / "fid" / "fidelity.md").read_text()


def test_fidelity_splits_m8_into_marker_effects_and_untouched_pixels(tiny_dataset_320, tmp_path):
    """The three parts partition M8 image by image (pixels and squared error add up to M8's), the marker
    image is close to its twin only on the untouched pixels, and a fill improves the marker pixels."""
    rep = fidelity_report(tiny_dataset_320, tmp_path / "fid", backends=("telea",), max_images=4)
    parts = ("m8_marker", "m8_effects", "m8_untouched")
    se = lambda r: 0.0 if not r["px"] or r["psnr"] == float("inf") else r["px"] * 255.0**2 / 10 ** (r["psnr"] / 10)
    for row in rep["per_image"]:
        for m, regs in row["methods"].items():
            assert sum(regs[p]["px"] for p in parts) == regs["m8"]["px"], (row["image"], m)
            assert sum(se(regs[p]) for p in parts) == pytest.approx(se(regs["m8"]), rel=1e-6), (row["image"], m)
    s = rep["summary"]
    assert s["raw"]["m8_marker"]["px"] > 0 and s["raw"]["m8_untouched"]["px"] > s["raw"]["m8_marker"]["px"]
    # the marker image differs from its twin by at most the influence threshold on untouched pixels
    # (measured: MAE 1.5, +18 dB over the marker pixels)
    assert s["raw"]["m8_untouched"]["mae"] <= 12 and s["raw"]["m8_untouched"]["psnr"] > s["raw"]["m8_marker"]["psnr"] + 12
    assert s["telea/feather"]["m8_marker"]["psnr"] > s["raw"]["m8_marker"]["psnr"] + 3  # measured +5.9 dB
    assert "shadows, reflections" in (tmp_path / "fid" / "fidelity.md").read_text()


BACKENDS_IGNORING_HOLE = {"telea": True, "ns": True, "biharmonic": True, "fsr": True}


@pytest.mark.parametrize("backend", sorted(BACKENDS_IGNORING_HOLE))
def test_whether_the_paper_double_pass_equals_a_single_8x_pass(tiny_dataset_320, tmp_path, backend):
    """All four read only known pixels, so pass 2 discards pass 1: the double pass IS the 8x pass."""
    rep = fidelity_report(tiny_dataset_320, tmp_path / backend, backends=(backend,), max_images=2)
    assert rep["paper_equals_8x"][backend]["all_images"] is BACKENDS_IGNORING_HOLE[backend]
    s = rep["summary"]
    # removing markers improves the pixels the marker changed
    assert s[f"{backend}/4x"]["influence"]["psnr"] > s["raw"]["influence"]["psnr"]


def test_inpaint_writes_a_new_folder_and_never_touches_inputs(tiny_dataset_320):
    before = _tree_digest(tiny_dataset_320 / "train_pbr")
    datagen("inpaint", tiny_dataset_320, "--backend", "telea", "--name", "rgb_inpaint_t", "--no-progress")
    after = _tree_digest(tiny_dataset_320 / "train_pbr")
    new = {k for k in after if "/rgb_inpaint_t/" in k or k.endswith("/.rgb_inpaint_t.datagen.json")}  # + its record
    assert new and {k: v for k, v in after.items() if k not in new} == before
    rec = json.loads((tiny_dataset_320 / "inpaint.json").read_text())["train_pbr/rgb_inpaint_t"]
    assert rec["backend"] == "telea" and rec["masks"] == ["mask_marker_d4", "mask_marker_d8"]
    for sd in scenes(tiny_dataset_320):
        for p in sorted((sd / "rgb_inpaint_t").iterdir()):
            out = cv2.imread(str(p))
            src = cv2.imread(str(sd / "rgb_marker" / p.name))
            m8 = read_mask(sd / "mask_marker_d8" / p.name)
            assert np.array_equal(out[~m8], src[~m8]), "only pixels inside M8 change"


class TinyLama(torch.nn.Module):
    """The big-lama interface (image [1,3,H,W] in [0,1], mask [1,1,H,W]) with trivial weights."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(4, 3, 3, padding=1)
        torch.nn.init.zeros_(self.conv.weight)
        torch.nn.init.constant_(self.conv.bias, 0.5)

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        assert image.shape[2] % 8 == 0 and image.shape[3] % 8 == 0
        x = torch.cat([image * (1 - mask), mask], dim=1)  # like LaMa: the hole is zeroed
        return image * (1 - mask) + torch.sigmoid(self.conv(x)) * mask


def test_lama_backend_runs_through_the_same_driver(tiny_dataset_320, tmp_path):
    weights = tmp_path / "tiny_lama.pt"
    torch.jit.script(TinyLama()).save(str(weights))
    datagen("inpaint", tiny_dataset_320, "--backend", "lama", "--lama-weights", weights, "--name", "rgb_lama", "--mode", "paper",
            "--device", "cpu", "--no-progress")
    sd = scenes(tiny_dataset_320)[0]
    out = cv2.imread(str(sd / "rgb_lama" / "000000.png"))
    m8 = read_mask(sd / "mask_marker_d8" / "000000.png")
    # sigmoid(0.5) * 255 = 159 everywhere the model filled
    assert m8.any() and np.abs(out[m8].astype(int) - 159).max() <= 1
    rep = fidelity_report(tiny_dataset_320, tmp_path / "fid", backends=("lama",), max_images=1,
                          lama_weights=str(weights), device="cpu")
    assert rep["paper_equals_8x"]["lama"]["all_images"]


def _assert_error(p, *needles):
    assert p.returncode != 0 and "Traceback" not in p.stderr, p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


def _copy(ds, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(ds, dst)
    for f in ("masks.json", "inpaint.json"):
        (dst / f).unlink(missing_ok=True)
    for sd in scenes(dst):
        for d in sd.iterdir():
            if d.name.lstrip(".").startswith(("mask_marker_proj", "mask_marker_d", "rgb_inpaint", "rgb_lama")):
                shutil.rmtree(d) if d.is_dir() else d.unlink()  # the folders and their records
    return dst


def _nothing_written(ds):
    assert not (ds / "masks.json").exists()
    for sd in scenes(ds):
        assert not [d for d in sd.iterdir() if d.name.startswith(("mask_marker_proj", ".mask"))]


def test_bad_input_is_reported_and_nothing_written(tiny_dataset_320, tmp_path):
    ds = _copy(tiny_dataset_320, tmp_path)
    sd = scenes(ds)[0]
    # depth of another size
    d = cv2.imread(str(sd / "depth_marker" / "000000.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(sd / "depth_marker" / "000000.png"), d[:100, :100])
    _assert_error(datagen("masks", ds, check=False), "depth_marker/000000.png", "100x100", "320x240")
    _nothing_written(ds)
    # missing depth
    (sd / "depth_marker" / "000000.png").unlink()
    _assert_error(datagen("masks", ds, check=False), "depth 000000 missing")
    _nothing_written(ds)
    # unknown backend, missing weights: checked before inpainting anything
    shutil.copy(tiny_dataset_320 / "train_pbr" / sd.name / "depth_marker" / "000000.png", sd / "depth_marker")
    datagen("masks", ds, "--no-progress")
    _assert_error(datagen("inpaint", ds, "--backend", "magic", check=False), "unknown inpainting backend 'magic'")
    _assert_error(datagen("inpaint", ds, "--backend", "lama", "--lama-weights", tmp_path / "none.pt", check=False),
                  "none.pt", "not found")
    assert not list(ds.rglob("rgb_inpaint"))
    # an inpainting mask of the wrong size
    m = cv2.imread(str(sd / "mask_marker_d8" / "000001.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(sd / "mask_marker_d8" / "000001.png"), m[:50])
    _assert_error(datagen("inpaint", ds, "--backend", "telea", check=False), "mask_marker_d8", "changed since",
                  "rerun `datagen masks`")
    assert not list(ds.rglob("rgb_inpaint"))


def test_real_capture_with_a_world_frame_markers_file(tiny_dataset_320, tmp_path):
    real, world = _real_style(tiny_dataset_320, tmp_path)
    mfile = tmp_path / "mocap.json"
    mfile.write_text(json.dumps({"frame": "world", "radius": 6.0, "scenes": world}))
    datagen("masks", real, "--markers", mfile, "--no-progress")
    for sd in scenes(real):
        ours = sd / "mask_marker_proj"
        ref = tiny_dataset_320 / "train_pbr" / sd.name / "mask_marker_proj"
        for p in sorted(ours.iterdir()):
            assert np.array_equal(read_mask(p), read_mask(ref / p.name)), p
    datagen("inpaint", real, "--backend", "telea", "--no-progress")
    assert all((sd / "rgb_inpaint" / "000000.png").is_file() for sd in scenes(real))


def test_object_frame_markers_file_and_its_errors(tiny_dataset_320, tmp_path):
    real, _ = _real_style(tiny_dataset_320, tmp_path)
    from datagen.objects import ObjectLibrary
    lib = ObjectLibrary()
    objects = {str(i): lib.get(i).marker_centers.tolist() for i in (1, 2)}
    good = tmp_path / "obj.json"
    good.write_text(json.dumps({"frame": "object", "radius": 6.0, "objects": objects}))
    datagen("masks", real, "--markers", good, "--no-progress")
    for sd in scenes(real):
        ref = tiny_dataset_320 / "train_pbr" / sd.name / "mask_marker_proj"
        for p in sorted((sd / "mask_marker_proj").iterdir()):
            assert np.array_equal(read_mask(p), read_mask(ref / p.name)), p
    for name, body, needles in [
        ("unknown_object", {"frame": "object", "objects": {"99": [[0, 0, 0]]}}, ["objects entry '99'"]),
        ("unknown_image", {"frame": "world", "images": {"0/57": [[0, 0, 0]]}}, ["images entry '0/57'"]),
        ("nan", {"frame": "object", "objects": {"1": [[0, float("nan"), 0]]}}, ["non-finite"]),
        ("inf", {"frame": "world", "scenes": {"0": [[float("inf"), 0, 0]]}}, ["non-finite"]),
    ]:
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(body))
        before = _tree_digest(real)
        _assert_error(datagen("masks", real, "--markers", f, check=False), str(f), *needles)
        assert _tree_digest(real) == before


def test_distorted_camera_is_rejected(tiny_dataset_320, tmp_path):
    real, world = _real_style(tiny_dataset_320, tmp_path)
    sd = scenes(real)[0]
    cams = json.loads((sd / "scene_camera.json").read_text())
    cams["0"]["cam_dist"] = [-0.1, 0.01, 0, 0, 0]
    (sd / "scene_camera.json").write_text(json.dumps(cams))
    mfile = tmp_path / "mocap.json"
    mfile.write_text(json.dumps({"frame": "world", "scenes": world}))
    _assert_error(datagen("masks", real, "--markers", mfile, check=False), "lens distortion", "undistort")


def test_default_backend_beats_raw_and_telea_8x_on_objects_it_never_saw(tmp_path):
    """At 640x480 (the default recipe's resolution), where markers are 5-10 px in radius, on the objects
    `datagen objects --unseen` makes (no shipped recipe renders them, so the shipped model never trained on
    them), seen by their own camera (fx != fy)."""
    import yaml

    from conftest import TINY
    from datagen.inpaint.driver import DEFAULT_BACKEND, resolve_backend
    datagen("objects", "--unseen", "--out", tmp_path / "unseen")
    recipe = yaml.safe_load(TINY.read_text())
    recipe["objects"].pop("targets")
    recipe["objects"]["bop_dataset"] = str(tmp_path / "unseen")
    recipe["render"].pop("intrinsics")
    recipe["render"].pop("resolution")
    recipe["cameras"]["distance_mm"] = [500, 800]
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))
    out = tmp_path / "vga"
    datagen("render", tmp_path / "r.yaml", "--out", out, "--scenes", "1", "--no-progress")
    assert json.loads((out / "camera.json").read_text())["width"] == 640
    datagen("masks", out, "--no-progress")
    rep = fidelity_report(out, tmp_path / "fid", backends=("telea", "fsr", DEFAULT_BACKEND))
    s = rep["summary"]
    backend, mode, _ = resolve_backend(None, None, None, "")
    best = s[f"{backend}/{mode}"]
    print({m: {r: round(v[r]["psnr"], 2) for r in ("m8", "influence")} for m, v in s.items()})
    for region in ("m8", "influence"):  # a default that does worse than leaving the markers in is a defect
        assert best[region]["psnr"] > s["raw"][region]["psnr"] + 1.0, region
        assert best[region]["psnr"] > s["telea/8x"][region]["psnr"], region
        assert best[region]["psnr"] > s["fsr/feather"][region]["psnr"], region


def test_fast_png_round_trips_a_render_exactly_and_falls_back_where_fpng_cannot(tiny_dataset, tmp_path):
    """Inpainted images are written through fpng: any PNG reader gets the render's pixels back exactly;
    what fpng does not write (grey, 16-bit) goes through OpenCV at the given zlib level."""
    from PIL import Image

    from datagen.fileio import encode_image, read_image, write_image_atomic
    src = sorted(tiny_dataset.rglob("rgb_marker/*.png"))[0]
    rgb = read_image(src)
    fast = encode_image(rgb, ".png", fast_png=True)
    assert fast[:8] == b"\x89PNG\r\n\x1a\n" and fast != encode_image(rgb, ".png", png_level=1)
    p = tmp_path / "fast.png"
    write_image_atomic(p, rgb, fast_png=True)
    assert p.read_bytes() == fast
    assert np.array_equal(read_image(p), rgb)                      # OpenCV (BGR file order handled)
    assert np.array_equal(np.asarray(Image.open(p).convert("RGB")), rgb)  # and PIL
    rgba = np.dstack([rgb, np.arange(rgb.size // 3, dtype=np.uint8).reshape(rgb.shape[:2])])
    write_image_atomic(tmp_path / "a.png", rgba, fast_png=True)
    assert np.array_equal(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]], rgba)
    for img in (rgb[..., 0].copy(), (rgb.astype(np.uint16) * 257)):  # grey, 16-bit: OpenCV's encoder
        assert encode_image(img, ".png", png_level=1, fast_png=True) == encode_image(img, ".png", png_level=1)
