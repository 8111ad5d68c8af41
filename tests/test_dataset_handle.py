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
from datagen.pose.realcompare import OWN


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
    # stage records too (masks.json, inpaint.json, each folder's .NAME.datagen.json): every step that
    # checks or resumes a stage asks for them, and each is read from disk once while it is unchanged
    assert max(n["disk"].values()) == 1, {str(p): c for p, c in n["disk"].items() if c > 1}


@pytest.mark.slow
def test_variants_list_each_split_once_and_read_each_label_file_once(render, tmp_path, monkeypatch):
    from datagen.variants import build_variants
    n = _count(monkeypatch)
    build_variants(render, tmp_path / "V", progress=False)
    _check_counts(n, render)
    # a rerun into a new OUT resumes the masks and the inpainting from their records: still one listing per
    # split, one read per label file and one per record, however many steps consult it
    for c in n.values():
        c.clear()
    build_variants(render, tmp_path / "V2", progress=False)
    _check_counts(n, render)
    assert n["read_record"] and max(n["read_record"].values()) >= 2  # asked for by several steps, read once
    assert n["disk"][render / "masks.json"] == 1 and n["disk"][render / "inpaint.json"] == 1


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


def _count_all(monkeypatch):
    """_count with every stage module loaded, so export, train and real-test's own readers are counted."""
    import datagen.bench  # noqa: F401
    import datagen.export.layout  # noqa: F401
    import datagen.export.snippets  # noqa: F401
    import datagen.perturb  # noqa: F401
    import datagen.pose.realcompare  # noqa: F401
    import datagen.pose.train  # noqa: F401
    import datagen.rest  # noqa: F401
    return _count(monkeypatch)


def _once(n, *splits):
    """Each split listed once and every JSON file (labels, models_info, camera, targets, run and stage
    records) read from disk at most once."""
    assert dict(n["list_scenes"]) == {s: 1 for s in splits}, dict(n["list_scenes"])
    assert n["disk"] and max(n["disk"].values()) == 1, {str(p): c for p, c in n["disk"].items() if c > 1}


@pytest.mark.slow
@pytest.mark.parametrize("trainer", ["gdrnpp", "zebrapose"])
def test_export_lists_each_split_once_and_reads_each_file_once(render, tmp_path, monkeypatch, trainer):
    """Validation's reads serve the export (scenes, labels, camera, models_info, targets), and what the
    export writes is handed on to the detections and the trainer's files instead of read back: the only
    read of an exported file is its final validation."""
    from datagen.export.layout import export_dataset
    n = _count_all(monkeypatch)
    export_dataset(render, tmp_path / "E", trainer, progress=False)
    _once(n, render / "train_pbr", render / "test")
    exported = {p for p in n["disk"] if tmp_path / ".tmp_E" in p.parents}
    assert any(p.name == "scene_gt.json" for p in exported)  # the export's validation read them, once


@pytest.mark.slow
def test_train_and_real_test_list_each_split_once_and_read_each_file_once(render, tmp_path, monkeypatch):
    """`train`: validation's reads serve the fingerprint, the crops and the object tables. `real-test`:
    each run.json once, the view built, listed and read once for every run's prediction and scoring, the
    training set once for the floor's mean pose and the rest coverage, its test split (the held-out renders
    of the errors by stage) once; a rerun reads its records once."""
    from datagen.pose.realcompare import parse_runs, run_real_test
    from datagen.pose.train import train
    real = tmp_path / "real"
    real.mkdir()
    for d in ("models", "test"):
        shutil.copytree(render / d, real / d)
    n = _count_all(monkeypatch)
    train(render, tmp_path / "run", epochs=1, device="cpu", progress=False)
    _once(n, render / "train_pbr")
    for c in n.values():
        c.clear()
    run_real_test(parse_runs([f"a={tmp_path / 'run'}"]), f"{real}:test", tmp_path / "rt", "cpu")
    view = tmp_path / "rt" / "view"
    _once(n, real / "test", view / "test", render / "train_pbr", render / "test")
    assert n["disk"][tmp_path / "run" / "run.json"] == 1
    for c in n.values():
        c.clear()
    run_real_test(parse_runs([f"a={tmp_path / 'run'}"]), f"{real}:test", tmp_path / "rt", "cpu")  # all reused
    assert n["disk"][tmp_path / "rt" / ".view.datagen.json"] == 1 and n["disk"][tmp_path / "rt" / OWN] == 1
    _once(n, view / "test", render / "train_pbr", render / "test")  # the view is current: the real split is not
    # walked again


@pytest.mark.slow
def test_perturb_grid_lists_once_and_reads_each_file_once(render, tmp_path, monkeypatch):
    """Every point of a noise grid plans, checks and writes from one handle: one listing of the split, one
    read of each label (it was 2 per point, 25 on the paper's grid) and one fingerprint of the source."""
    from datagen.perturb import perturb_grid
    n = _count_all(monkeypatch)
    recs = perturb_grid(render, tmp_path / "G", [0.0, 2.5], [0.0, 4.0], seed=1)
    assert len(recs) == 4 and all((tmp_path / "G" / d / "perturb.json").is_file()
                                  for d in ("noiseR0t0", "noiseR2.5t4"))
    _once(n, render / "train_pbr", render / "test")
