"""One dataset handle (datagen/bop/dataset.py): `datagen variants` lists each split once and reads each label
file once, however many stages (validation, masks, inpainting, five variant writers) use them."""
from __future__ import annotations

import collections
import shutil
import sys
from pathlib import Path

import pytest

from datagen.bop.dataset import LABELS, open_dataset
from datagen.bop.reader import list_scenes
from datagen.bop.writer import targets_file
from datagen.bop.writer import test_targets as bop19_targets
from datagen.errors import DatagenError
from datagen.fileio import read_json, write_json_atomic
from datagen.guard import fingerprint, read_record


@pytest.fixture
def render(tiny_dataset, tmp_path):
    """A copy of the tiny render (variants write masks and rgb_inpaint/ into it) with a test split: the
    train scenes again, which is all variants need of one."""
    root = tmp_path / "render"
    shutil.copytree(tiny_dataset, root)
    shutil.copytree(root / "train_pbr", root / "test")
    write_json_atomic(targets_file(root, "test"), bop19_targets(root / "test"), indent=None)
    return root


def _count(monkeypatch):
    """Count list_scenes, read_json and read_record calls wherever a datagen module holds those names,
    and every JSON file read from disk by any reader (validation reads with json.loads of read_text)."""
    import datagen.inpaint.driver  # noqa: F401  (the stages variants reach: their names are patched too)
    import datagen.markers.stage  # noqa: F401
    import datagen.variants  # noqa: F401
    n = {"list_scenes": collections.Counter(), "read_json": collections.Counter(),
         "read_record": collections.Counter(), "disk": collections.Counter()}

    def counted(name, fn):
        def wrapper(p, *a, **k):
            n[name][Path(p)] += 1
            return fn(p, *a, **k)
        return wrapper
    originals = {"list_scenes": list_scenes, "read_json": read_json, "read_record": read_record}
    for mod in [m for name, m in sys.modules.items() if name.startswith("datagen")]:
        for name, fn in originals.items():
            if getattr(mod, name, None) is fn:
                monkeypatch.setattr(mod, name, counted(name, fn))
    read_text = Path.read_text

    def counted_read_text(self, *a, **k):
        if self.suffix == ".json":
            n["disk"][self] += 1
        return read_text(self, *a, **k)
    monkeypatch.setattr(Path, "read_text", counted_read_text)
    return n


def _check_counts(n, root):
    assert dict(n["list_scenes"]) == {root / "train_pbr": 1, root / "test": 1}, "each split listed once"
    labels = {p: c for p, c in n["disk"].items() if p.name in LABELS}
    assert labels and max(labels.values()) == 1, {str(p): c for p, c in labels.items() if c > 1}
    assert not any(p.name in LABELS for p in n["read_json"] if n["read_json"][p] > 1)
    return {p.name: c for p, c in n["read_record"].items()}


@pytest.mark.slow
def test_variants_list_each_split_once_and_read_each_label_file_once(render, tmp_path, monkeypatch):
    from datagen.variants import build_variants
    n = _count(monkeypatch)
    build_variants(render, tmp_path / "V", progress=False)
    rec = _check_counts(n, render)
    # stage records (.NAME.datagen.json) are written while the command runs and read from disk: masks see
    # M0's missing record before making it, inpainting checks each mask folder once
    assert rec and max(rec.values()) <= 2, rec
    assert n["disk"][render / "masks.json"] <= 2
    # a rerun into a new OUT resumes the masks and the inpainting from their records: still one listing per
    # split and one read per label file; the records are checked by each stage, under its own lock
    for c in n.values():
        c.clear()
    build_variants(render, tmp_path / "V2", progress=False)
    rec = _check_counts(n, render)
    assert rec and max(rec.values()) <= 4, rec


@pytest.mark.slow
def test_handle_answers_as_the_readers_do(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    assert open_dataset(ds) is ds
    scenes = ds.scenes("train_pbr")
    assert scenes == list_scenes(tiny_dataset / "train_pbr")
    sd = scenes[0]
    assert ds.gt(sd) == read_json(sd / "scene_gt.json") and ds.gt(sd) is ds.gt(sd)
    assert ds.image_ids(sd) == sorted(int(k) for k in read_json(sd / "scene_gt.json"))
    assert ds.splits == ["train_pbr"]
    # the same digest as guard.fingerprint, for rendered folders (walked once) and others (walked each time)
    paths = [sd / "rgb_marker", sd / "mask_visib", sd / "scene_gt.json", sd / "nothing_here", tiny_dataset / "models",
             sd / "mask_marker"]
    assert ds.fingerprint(*paths) == fingerprint(*paths) == ds.fingerprint(*paths)
    # errors are the readers' own, raised where a stage first needs the thing
    with pytest.raises(DatagenError, match="split folder not found"):
        ds.scenes("test_nothing")
    with pytest.raises(DatagenError, match=f"{tiny_dataset / 'nope'}: dataset folder not found"):
        open_dataset(tiny_dataset / "nope").check_root()
    with pytest.raises(DatagenError, match=r"rgb_nothing: missing; because"):
        ds.require_folders("train_pbr", ("rgb", "rgb_nothing"), "because")
