"""Cycles devices: what is chosen and recorded, a missing device is an error, and on a GPU the labels
equal the CPU's (masks identical, depth within depth_scale)."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT, TINY, TINY_ARGS, datagen
from helpers import scenes

pytestmark = pytest.mark.slow


def _found() -> dict:
    code = "import json; from datagen.render.devices import available; print(json.dumps(available()))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


FOUND = None


def found() -> dict:
    global FOUND
    if FOUND is None:
        FOUND = _found()
    return FOUND


def test_auto_device_is_recorded_and_a_missing_device_is_an_error(tiny_dataset, tmp_path):
    gpu = next((t for t in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL") if found().get(t)), None)
    for sd in scenes(tiny_dataset):
        rec = json.loads((sd / "scene_timings.json").read_text())["device"]
        assert rec["type"] == (gpu or "CPU") and rec["names"]
    missing = next((t for t in ("OPTIX", "CUDA", "HIP", "ONEAPI") if t in found() and not found()[t]), None)
    if missing is None:
        pytest.skip("every device type this Blender knows is present here")
    out = tmp_path / "o"
    p = datagen("render", TINY, "--out", out, *TINY_ARGS, "--device", missing.lower(), check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert f"no {missing} device on this machine" in p.stderr and "devices found: CPU" in p.stderr
    assert not out.exists(), "nothing written"
    p = datagen("render", TINY, "--out", out, *TINY_ARGS, "--device", "vulkan", check=False)
    assert p.returncode == 2 and "render.device" in p.stderr and "'cuda'" in p.stderr, p.stderr


def test_gpu_labels_equal_cpu_labels(tiny_dataset, tmp_path):
    gpu = next((t for t in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL") if found().get(t)), None)
    if gpu is None:
        pytest.skip("no GPU here (run on a machine with one)")
    cpu, g = tmp_path / "cpu", tmp_path / "gpu"
    datagen("render", TINY, "--out", cpu, *TINY_ARGS, "--device", "cpu")
    datagen("render", TINY, "--out", g, *TINY_ARGS, "--device", gpu.lower())
    for a, b in zip(scenes(cpu), scenes(g)):
        assert (a / "scene_gt.json").read_text() == (b / "scene_gt.json").read_text()
        for d in ("mask", "mask_visib", "mask_marker", "mask_markeraug"):
            for f in sorted((a / d).iterdir()):
                assert np.array_equal(cv2.imread(str(f), cv2.IMREAD_UNCHANGED),
                                      cv2.imread(str(b / d / f.name), cv2.IMREAD_UNCHANGED)), f
        for f in sorted((a / "depth").iterdir()):
            da = cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(int)
            db = cv2.imread(str(b / "depth" / f.name), cv2.IMREAD_UNCHANGED).astype(int)
            assert np.abs(da - db).max() <= 1, f  # one depth_scale step


def test_optix_denoiser_without_an_optix_device_is_refused(tmp_path):
    if found().get("OPTIX"):
        pytest.skip("this machine has OptiX")
    r = tmp_path / "recipe.yaml"
    import yaml
    body = yaml.safe_load(TINY.read_text())
    body["render"].update(denoiser="optix", twins="full")
    r.write_text(yaml.safe_dump(body))
    out = tmp_path / "o"
    p = datagen("render", r, "--out", out, *TINY_ARGS, "--device", "cpu", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "render.denoiser: optix needs an OptiX device" in p.stderr and "oidn" in p.stderr
    assert not out.exists(), "nothing written"
    body["render"]["denoiser"] = "nlm"
    r.write_text(yaml.safe_dump(body))
    p = datagen("render", r, "--out", out, *TINY_ARGS, check=False)
    assert p.returncode == 2 and "render.denoiser" in p.stderr and "oidn" in p.stderr, p.stderr
    body["render"].update(denoiser="optix", twins="influence")  # Cycles' own denoiser needs full twins
    r.write_text(yaml.safe_dump(body))
    p = datagen("render", r, "--out", out, *TINY_ARGS, check=False)
    assert p.returncode == 2 and "needs render.twins: full" in p.stderr, p.stderr
    assert not out.exists()


def test_auto_says_which_device_it_chose(tmp_path):
    gpu = next((t for t in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL") if found().get(t)), None)
    p = datagen("render", TINY, "--out", tmp_path / "o", *TINY_ARGS, "--scenes", "1", "--views", "1")
    want = gpu or "CPU"
    assert f"rendering on {want}" in p.stderr and f"device: {want}" in p.stdout, (p.stdout, p.stderr)


def test_gpus_naming_a_missing_index_is_refused(tmp_path):
    out = tmp_path / "o"
    p = datagen("render", TINY, "--out", out, *TINY_ARGS, "--gpus", "7", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "--gpus 7" in p.stderr and "devices found:" in p.stderr
    assert not out.exists(), "nothing written"
