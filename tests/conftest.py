"""Shared fixtures: tiny datasets rendered once per session with the real Blender renderer."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from contextlib import contextmanager

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "blender_scenes" / "tiny.yaml"
# 160x120 keeps instances above 500 px so the alignment tests mean something, and stays fast.
TINY_ARGS = ["--resolution", "160x120", "--no-progress"]


def datagen(*args, check=True, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.run([sys.executable, "-m", "datagen.cli", *map(str, args)], capture_output=True, text=True,
                       env=env, cwd=ROOT, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"datagen {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr[-4000:]}")
    return p


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "ds"
    datagen("render", TINY, "--out", out, *TINY_ARGS)
    return out


@pytest.fixture(scope="session")
def tiny_dataset_again(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny_again") / "ds"
    datagen("render", TINY, "--out", out, *TINY_ARGS)
    return out


@pytest.fixture(scope="session")
def tiny_dataset_fxfy(tmp_path_factory) -> Path:
    """The tiny recipe through a camera with non-square pixels (fy = 1.1 fx, as no real camera has,
    so a label that treats the pixels as square misses by pixels) and the principal point off-centre."""
    import yaml
    recipe = yaml.safe_load(TINY.read_text())
    recipe["render"]["intrinsics"] = {"fx": 75.0, "fy": 82.5, "cx": 42.2, "cy": 27.6}
    root = tmp_path_factory.mktemp("tiny_fxfy")
    (root / "tiny_fxfy.yaml").write_text(yaml.safe_dump(recipe))
    datagen("render", root / "tiny_fxfy.yaml", "--out", root / "ds", *TINY_ARGS)
    return root / "ds"


@pytest.fixture(scope="session", params=["square", "fx!=fy"])
def any_camera_dataset(request) -> Path:
    """The tiny render with square pixels, then with fx != fy: the label tests run on both."""
    return request.getfixturevalue("tiny_dataset" if request.param == "square" else "tiny_dataset_fxfy")


@pytest.fixture(scope="session")
def tiny_dataset_320(tmp_path_factory) -> Path:
    """320x240: markers cover 20-50 px, enough to measure masks marker by marker."""
    out = tmp_path_factory.mktemp("tiny320") / "ds"
    datagen("render", TINY, "--out", out, "--resolution", "320x240", "--no-progress")
    datagen("masks", out, "--no-progress")
    return out


@contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of `size` mounted at `path` for the block (skips the test where mounting needs root)."""
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=False)
