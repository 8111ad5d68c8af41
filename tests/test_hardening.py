"""Issue 38, the surfaces added last (learned remover, train-remover, texture folders, image-stats,
sheet-materials, study options), tried as a careful and as a hostile user would: each case is exit 2
with a message naming the file, flag or value and the fix, before anything is written, no traceback.
Real files throughout: NaN weights saved by torch from real models, a PNG whose header claims
30000x30000 (a valid 110 kB file that decodes to 900 megapixels), EXR maps with NaN and inf."""
from __future__ import annotations

import hashlib
import json
import resource
import shutil
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from datagen import appearance
from datagen.errors import DatagenError
from datagen.fileio import image_header_size
from datagen.guard import check_own_files, record_own_files
from datagen.inpaint.learned import DEFAULT_MODEL, load_remover
from datagen.pose.weights import load_weights, pick_device

from conftest import TINY, TINY_ARGS, datagen
from helpers import scenes

pytestmark = pytest.mark.slow


def _fails(p, *needles, rc=2):
    assert p.returncode == rc and "Traceback" not in p.stderr, (p.returncode, p.stderr[-3000:])
    for n in needles:
        assert n in p.stderr, (n, p.stderr[-3000:])


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def png_bomb(path: Path, w: int = 30000, h: int = 30000) -> Path:
    """A valid 1-bit greyscale PNG of w x h (all black): about 110 kB for 30000x30000, 900 megapixels
    (2.7 GB as the RGB image OpenCV would decode it to). Written with zlib directly, in about a second."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    row = b"\0" * (1 + (w + 7) // 8)  # filter byte + packed bits
    z = zlib.compressobj(9)
    idat = b"".join(z.compress(row * 1000) for _ in range(h // 1000)) + z.compress(row * (h % 1000)) + z.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def write_exr(path: Path, img: np.ndarray) -> Path:
    import OpenEXR
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": img.astype(np.float32)}).write(str(path))
    return path


def _recipe(tmp_path: Path, extra: str, name: str = "recipe.yaml") -> Path:
    p = tmp_path / name
    p.write_text(TINY.read_text() + extra)
    return p


@pytest.fixture(scope="module")
def work(tiny_dataset, tmp_path_factory):
    """A copy of the tiny render with its masks, and a 1-epoch gdr run on it."""
    root = tmp_path_factory.mktemp("hardening")
    ds = root / "ds"
    shutil.copytree(tiny_dataset, ds)
    datagen("masks", ds, "--no-progress")
    run = root / "run"
    datagen("train", ds, "--out", run, "--epochs", "1", "--no-progress")
    return ds, run


# ----------------------------------------------------------------------------- weights: NaN, text, devices

def _nan(state: dict) -> dict:
    return {k: torch.full_like(v, float("nan")) if isinstance(v, torch.Tensor) and v.is_floating_point() else v
            for k, v in state.items()}


def test_a_remover_of_nan_weights_is_refused_before_any_image_is_written(work, tmp_path):
    """It used to fill every marker with NaN, written as black, and `validate` passed."""
    ds, _ = work
    blob = torch.load(DEFAULT_MODEL, weights_only=True)
    nan = tmp_path / "nan_remover.pt"
    torch.save({**blob, "state_dict": _nan(blob["state_dict"])}, nan)
    with pytest.raises(DatagenError, match="NaN or infinite"):
        load_remover(nan, "cpu")
    one_inf = {k: v.clone() for k, v in blob["state_dict"].items()}
    one_inf["head.bias"][0] = float("inf")  # a single bad value is found too
    torch.save({**blob, "state_dict": one_inf}, tmp_path / "inf_remover.pt")
    with pytest.raises(DatagenError, match="tensor 'head.bias' holds 1 NaN or infinite value"):
        load_remover(tmp_path / "inf_remover.pt", "cpu")
    load_remover(DEFAULT_MODEL, "cpu")  # the shipped model loads: the check refuses only what is broken
    before = _digest(ds)
    p = datagen("inpaint", ds, "--backend", "learned", "--remover", nan, "--name", "rgb_nan", "--no-progress",
                check=False)
    _fails(p, f"{nan}: tensor '", "NaN or infinite", "train-remover")
    assert _digest(ds) == before, "nothing written"


def test_an_estimator_of_nan_weights_is_neither_resumed_nor_predicted_from(work, tmp_path):
    """A NaN checkpoint used to be resumed silently into a 100 % NaN model.pt, and `predict` from a NaN
    model.pt ended in LinAlgError: SVD did not converge."""
    ds, run = work
    ckpt_run = tmp_path / "unfinished"
    shutil.copytree(run, ckpt_run)
    (ckpt_run / "model.pt").unlink()
    (ckpt_run / "run.json").unlink()
    c = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save({**c, "model": _nan(c["model"])}, ckpt_run / "checkpoint.pt")
    p = datagen("train", ds, "--out", ckpt_run, "--epochs", "1", "--no-progress", check=False)
    _fails(p, f"{ckpt_run / 'checkpoint.pt'}: tensor 'model.", "NaN or infinite", "delete it")
    assert not (ckpt_run / "model.pt").exists()

    model_run = tmp_path / "finished"
    shutil.copytree(run, model_run)
    m = torch.load(run / "model.pt", weights_only=True)
    torch.save({**m, "model": _nan(m["model"])}, model_run / "model.pt")
    out = tmp_path / "r.csv"
    p = datagen("predict", model_run, "--dataset", ds, "--split", "train_pbr", "--out", out, check=False)
    _fails(p, f"{model_run / 'model.pt'}: tensor 'model.", "NaN or infinite", "retrain")
    assert not out.exists()
    with pytest.raises(DatagenError, match="NaN or infinite"):  # --init reads it with the same check
        load_weights(model_run / "model.pt", "cpu")
    load_weights(run / "model.pt", "cpu")  # the real run's weights pass


def test_a_text_file_given_as_weights_is_named(work, tmp_path):
    """It used to end in `KeyError: 101` (the unpickler reading the text's first byte as an opcode)."""
    ds, run = work
    for i, (text, needle) in enumerate((("echo this is not a model\n", "it begins b'echo this"),
                                         ("# notes\n", "it begins b'# notes"), ("", "it is empty"))):
        txt = tmp_path / f"notes{i}.pt"
        txt.write_text(text)
        with pytest.raises(DatagenError, match=f"no torch file at all: {needle}"):
            load_remover(txt, "cpu")
        with pytest.raises(DatagenError, match=f"not a datagen model or checkpoint, or corrupt .no torch file at all: "
                                               f"{needle}"):
            load_weights(txt, "cpu")
    p = datagen("inpaint", ds, "--backend", "learned", "--remover", tmp_path / "notes0.pt", "--name", "rgb_txt",
                "--no-progress", check=False)
    _fails(p, f"{tmp_path / 'notes0.pt'}: no torch file at all", "train-remover")
    assert not list(ds.glob("*/*/rgb_txt"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine where torch sees no CUDA GPU")
def test_devices_that_are_not_there_are_refused_before_any_work(work, tmp_path):
    """`--device cuda` without CUDA used to call the shipped remover 'a pickle ... or corrupt', and
    train-remover's `--device cuda` and `--device tpu` ended in tracebacks."""
    ds, run = work
    for name, needle in (("cuda", "torch sees no CUDA GPU"), ("cuda:1", "torch sees no CUDA GPU"),
                         ("tpu", "not a device datagen runs torch on"), ("", "not a device")):
        with pytest.raises(DatagenError, match=needle):
            pick_device(name)
    assert str(pick_device("cpu")) == "cpu" and str(pick_device("auto")) == "cpu"
    out = tmp_path / "m.pt"
    for dev, needle in (("cuda", "--device cuda: torch sees no CUDA GPU"), ("tpu", "--device 'tpu': not a device")):
        p = datagen("train-remover", ds, "--out", out, "--steps", "2", "--device", dev, "--no-progress", check=False)
        _fails(p, needle, "cpu", "auto")
    assert not out.exists() and not (tmp_path / ".m.pt.ckpt").exists()
    before = _digest(ds)
    p = datagen("inpaint", ds, "--backend", "learned", "--device", "cuda", "--name", "rgb_gpu", "--no-progress",
                check=False)
    _fails(p, "--device cuda: torch sees no CUDA GPU", "--device cpu")
    p = datagen("train", ds, "--out", tmp_path / "run", "--epochs", "1", "--device", "cuda", "--no-progress",
                check=False)
    _fails(p, "--device cuda: torch sees no CUDA GPU")
    assert _digest(ds) == before and not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- image bombs

def test_image_sizes_are_read_from_the_header_before_decoding(tmp_path):
    """A 110 kB PNG claiming 30000x30000 used to take over 4 GB in 20-30 s, in a texture folder or given
    to image-stats; now the header is read (PIL) and the file refused at once."""
    (tmp_path / "stats").mkdir()
    bomb = png_bomb(tmp_path / "stats" / "big.png")
    assert bomb.stat().st_size < 200_000 and image_header_size(bomb) == (30000, 30000)
    tex = tmp_path / "textures"
    tex.mkdir()
    shutil.copy(bomb, tex / "floor.png")
    appearance._checked.cache_clear()
    t0 = time.perf_counter()
    with pytest.raises(DatagenError, match=r"floor.png: 30000x30000 \(900 megapixels\) by its header"):
        appearance.room_textures(tex)
    assert time.perf_counter() - t0 < 2
    # a Radiance .hdr (no PIL reader) is read from its resolution line, an EXR from OpenEXR's header
    hdr = tmp_path / "sky.hdr"
    hdr.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 30000 +X 60000\n" + b"\0" * 64)
    assert image_header_size(hdr) == (60000, 30000)
    with pytest.raises(DatagenError, match="60000x30000"):
        appearance.read_any_image(hdr)
    assert image_header_size(write_exr(tmp_path / "small.exr", np.ones((8, 16, 3)))) == (16, 8)

    p = datagen("image-stats", f"big={tmp_path / 'stats'}", check=False)
    _fails(p, f"{bomb}: 30000x30000", "33.6 megapixels image-stats measures at full size", "give --short-side")
    p = datagen("image-stats", f"big={tmp_path / 'stats'}", "--short-side", "480", check=False)
    _fails(p, f"{bomb}: 30000x30000", "134 megapixels datagen decodes", "downscale it")
    rec = _recipe(tmp_path, f"room:\n  texture_dir: {tex}\n  texture_prob: 1.0\n")
    out = tmp_path / "out"
    t0 = time.perf_counter()
    p = datagen("render", rec, "--out", out, *TINY_ARGS, check=False)
    _fails(p, f"{tex / 'floor.png'}: 30000x30000", "downscale it")
    assert time.perf_counter() - t0 < 60 and not out.exists(), "refused before anything is written"
    # the children's peak memory (every child so far: the bomb was never decoded by any of them)
    assert resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss < 2_000_000  # kB


def test_image_stats_refuses_images_it_cannot_measure(tmp_path):
    """A 1x1 image gave NaN statistics; a set of flat images likewise."""
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "a.png"), np.full((1, 1, 3), 128, np.uint8))
    _fails(datagen("image-stats", f"one={one}", check=False), f"{one / 'a.png'}: 1x1, too small for image-stats",
           "64 px")
    flat = tmp_path / "flat"
    flat.mkdir()
    cv2.imwrite(str(flat / "grey.png"), np.full((96, 128, 3), 128, np.uint8))
    _fails(datagen("image-stats", f"flat={flat}", check=False), "every image of set 'flat'", "flat (one colour)")
    ok = tmp_path / "ok"
    ok.mkdir()
    cv2.imwrite(str(ok / "noise.png"), np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8))
    p = datagen("image-stats", f"ok={ok}", check=False)
    assert p.returncode == 0 and "| ok | 1 |" in p.stdout and "nan" not in p.stdout, p.stderr


# ----------------------------------------------------------------------------- texture folders and HDRIs

def test_empty_or_text_only_texture_folders_and_broken_hdris_are_named(tmp_path):
    """An empty or text-only room.texture_dir used to render with no texture and no message; a NaN or
    inf HDRI is named with its count of bad values, where the first is, and the fix."""
    empty, text = tmp_path / "empty", tmp_path / "text"
    empty.mkdir()
    text.mkdir()
    (text / "notes.txt").write_text("textures go here\n")
    with pytest.raises(DatagenError, match=r"empty: room.texture_dir holds no images .* \(found: nothing\)"):
        appearance.room_textures(empty)
    with pytest.raises(DatagenError, match=r"holds no images .* \(found: notes.txt\)"):
        appearance.room_textures(text)
    sky = np.full((32, 64, 3), 0.5, np.float32)
    for name, value, needle in (("nan", np.nan, "75 NaN and 0 infinite value"), ("inf", np.inf, "0 NaN and 75 infinite")):
        img = sky.copy()
        img[5:10, 5:10] = value
        path = write_exr(tmp_path / f"{name}.exr", img)
        with pytest.raises(DatagenError, match=needle):
            appearance.hdri_stats(str(path))
    assert appearance.hdri_stats(str(write_exr(tmp_path / "ok.exr", sky)))["mean_up"] > 0
    # Radiance .hdr cannot hold NaN: OpenCV's encoder writes it as 0, so such a map reads black, and says why
    cv2.imwrite(str(tmp_path / "nan.hdr"), np.full((32, 64, 3), np.nan, np.float32))
    with pytest.raises(DatagenError, match=r"black \(every value 0\).*NaN or infinite values.*RGBE"):
        appearance.hdri_stats(str(tmp_path / "nan.hdr"))
    hdri = tmp_path / "hdri"
    hdri.mkdir()
    shutil.copy(tmp_path / "nan.exr", hdri / "sky.exr")
    out = tmp_path / "out"
    rec = _recipe(tmp_path, f"lights:\n  hdri_dir: {hdri}\n  hdri_prob: 1.0\n")
    _fails(datagen("render", rec, "--out", out, *TINY_ARGS, check=False), f"{hdri / 'sky.exr'}: 75 NaN",
           "remove it from lights.hdri_dir")
    rec = _recipe(tmp_path, f"room:\n  texture_dir: {text}\n", "text.yaml")
    _fails(datagen("render", rec, "--out", out, *TINY_ARGS, check=False), f"{text}: room.texture_dir holds no images",
           "remove the field")
    assert not out.exists()


# ----------------------------------------------------------------------------- sheet-materials

def test_sheet_materials_options_are_checked_and_a_users_files_kept(tmp_path):
    """--size 0x0 was a ZeroDivisionError, negative and 100000x100000 sizes were accepted, --out ''
    wrote into the current folder and files of the tiles' names were overwritten without a word."""
    for size in ("0x0", "-5x-5", "100000x100000", "15x120", "160x2049", "axb"):
        p = datagen("sheet-materials", "--out", tmp_path / "s", f"--size={size}", check=False)
        _fails(p, "argument --size: --size")
    p = datagen("sheet-materials", "--out", "", "--size", "32x24", check=False)
    _fails(p, "--out '': empty")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "wood.png").write_text("my own notes\n")
    p = datagen("sheet-materials", "--out", mine, "--size", "32x24", "--samples", "1", check=False)
    _fails(p, f"--out {mine}: holds wood.png", "did not write", "choose a new or empty folder")
    assert (mine / "wood.png").read_text() == "my own notes\n" and sorted(q.name for q in mine.iterdir()) == ["wood.png"]
    # a rerun replaces what the command wrote itself, and nothing that changed since
    names = ["wood.png", "materials_sheet.png"]
    sheet = tmp_path / "sheet"
    sheet.mkdir()
    for n in names:
        cv2.imwrite(str(sheet / n), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DatagenError, match="holds wood.png, materials_sheet.png"):
        check_own_files(sheet, names, "sheet-materials")
    record_own_files(sheet, names, "sheet-materials")
    check_own_files(sheet, names, "sheet-materials")
    (sheet / "wood.png").write_text("edited since\n")
    with pytest.raises(DatagenError, match="holds wood.png \\(1 file"):
        check_own_files(sheet, names, "sheet-materials")


# ----------------------------------------------------------------------------- outputs and study options

def test_train_remover_never_writes_into_its_input(work):
    """`--out` inside the input dataset used to write the model (and its checkpoint) into its rgb/."""
    ds, _ = work
    before = _digest(ds)
    out = scenes(ds)[0] / "rgb" / "m.pt"
    p = datagen("train-remover", ds, "--out", out, "--steps", "2", "--no-progress", check=False)
    _fails(p, f"--out {out}: is inside the input dataset {ds}", "write the model beside it")
    assert _digest(ds) == before
    # a killed training's checkpoint of NaN weights is not resumed (it used to be trained on, NaN to the end)
    from datagen.inpaint.learned import RemoverNet
    out = ds.parent / "remover.pt"
    ckpt = ds.parent / ".remover.pt.ckpt"
    torch.save({"format": "datagen-remover-checkpoint", "settings": {}, "step": 1, "history": [], "run": [],
                "seconds": 1.0, "net": _nan(RemoverNet().state_dict()), "opt": {}, "sched": {}}, ckpt)
    p = datagen("train-remover", ds, "--out", out, "--steps", "2", "--no-progress", check=False)
    _fails(p, f"{ckpt}: tensor 'net.e0.0.weight' holds", "NaN or infinite", f"delete {ckpt}")
    assert not out.exists()
    ckpt.unlink()


def test_study_options_are_checked_before_the_first_render(tiny_dataset, tmp_path):
    """`--compare-remover lama` (no LaMa weights can be given to a study) was refused after 45 s of
    rendering and variants (1072 files written); `--real-test` given twice was accepted."""
    out = tmp_path / "study"
    t0 = time.perf_counter()
    p = datagen("study", TINY, "--out", out, "--compare-remover", "lama", "--prepare-only", "--no-progress", check=False)
    _fails(p, "--compare-remover lama: the study takes no LaMa weights", "datagen fidelity")
    spec = f"{tiny_dataset}:train_pbr"
    p = datagen("study", TINY, "--out", out, "--real-test", spec, "--real-test", spec, "--prepare-only",
                "--no-progress", check=False)
    _fails(p, f"--real-test {spec}: the same split as --real-test {spec}", "once")
    assert time.perf_counter() - t0 < 60 and not out.exists()


def test_results_far_beyond_any_camera_are_refused_by_line(tiny_dataset, tmp_path):
    """t = 1e308 used to be scored, with a RuntimeWarning (overflow) on the way."""
    sd = scenes(tiny_dataset)[0]
    k, insts = next(iter(json.loads((sd / "scene_gt.json").read_text()).items()))
    g = insts[0]
    R = " ".join(map(str, np.array(g["cam_R_m2c"]).ravel()))
    csv = tmp_path / "r.csv"
    csv.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n{int(sd.name)},{k},{g['obj_id']},1,{R},1e308 0 600,0.1\n")
    p = datagen("evaluate", "--dataset", tiny_dataset, "--split", "train_pbr", "--results", csv, check=False)
    _fails(p, f"{csv}: line 2: malformed row", "farther than 1e+07 mm")
    assert "RuntimeWarning" not in p.stderr


# ----------------------------------------------------------------------------- TRAINING.md

def test_training_md_pins_setuptools_and_says_what_each_trainer_needs_built():
    """pip upgraded setuptools past 80 (no pkg_resources: pytorch_lightning 1.7.7 no longer imports), and
    GDRNPP's main_gdrn.py imports its compiled EGL renderer at start (engine_utils.py line 7)."""
    from datagen.export.snippets import howto
    facts = {"sym": [], "im_size": (640, 480)}
    md = {t: howto(t, "dgx", {"train_pbr": [0], "test": [0]}, {1: "teabox"}, 64, facts) for t in ("gdrnpp", "gdrnet")}
    for text in md.values():
        assert '"pytorch_lightning==1.7.7" "torchmetrics<0.12" "setuptools<81"' in text and "pkg_resources" in text
        # pip 24.1+ rejects 1.7.7's metadata (torch>=1.9.*); mmcv 1.x and detectron2 build against what is installed
        assert 'pip install "pip<24.1" "setuptools<81"' in text and "pip install --no-build-isolation" in text
        assert "Python 3.10" in text and "python3.10 -m venv" in text and '"mmcv<2"' in text
        assert text.index("pip install torch torchvision") < text.index('pip install "pip<24.1"')
        # step 3 imports what training imports (main_gdrn.py) and makes a training sample
        assert "python -c 'import core.gdrn_modeling.main_gdrn, mmcv;" in text and "ds[0]" in text
        assert "VOCdevkit/VOC2012" in text and "CHANGE_BG_PROB=0" in text
    assert "compile_cpp_egl_renderer.sh" in md["gdrnpp"] and "engine_utils.py`, whose line 7" in md["gdrnpp"]
    # their data_utils.py: `from collections import Sequence` (gone in 3.10); the renderer: EGL/GL, CUDA, PyOpenGL 3.1.7
    assert "from collections.abc import Sequence; from collections import /' core/utils/data_utils.py" in md["gdrnpp"]
    assert "collections.abc" not in md["gdrnet"] and "PyOpenGL" not in md["gdrnet"]
    assert '"PyOpenGL==3.1.7"' in md["gdrnpp"] and "libassimp-dev libegl-dev libgl-dev" in md["gdrnpp"]
    assert "find_package(CUDA REQUIRED)" in md["gdrnpp"] and "PyFrameObject" in md["gdrnpp"]
    assert "used with `TEST.USE_DEPTH_REFINE` or `DEBUG` only" not in md["gdrnpp"]
    assert "compile_cpp_egl_renderer.sh" not in md["gdrnet"] and "renderer need not be built" in md["gdrnet"]
