"""Running the BOP toolkit's own scripts, unchanged, on a datagen dataset.

The toolkit knows datasets by name only (`dataset_params.get_model_params` / `get_split_params`
hold a table of the public ones). `datagen bop-toolkit` registers one more name for the run: a
small bootstrap wraps those two functions, answering for NAME from the dataset's own files (object
ids, symmetric ids, image size, scene ids, depth range, image extensions) and deferring to the
originals for every other name, then runs the script with `runpy`. The dataset is reached through
a temporary `BOP_PATH` folder holding one link, NAME -> the dataset, so nothing is written into it.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from ..errors import DatagenError
from ..fileio import read_json
from .reader import list_scenes, list_splits

BOOTSTRAP = r'''
import json, os, runpy, sys
from os.path import join
facts = json.loads(os.environ["DATAGEN_BOP_FACTS"])
from bop_toolkit_lib import dataset_params as dp
_model, _split = dp.get_model_params, dp.get_split_params

def get_model_params(datasets_path, dataset_name, model_type=None):
    if dataset_name != facts["name"]:
        return _model(datasets_path, dataset_name, model_type)
    models = join(datasets_path, dataset_name, "models" + ("_" + model_type if model_type else ""))
    return {"obj_ids": facts["obj_ids"], "symmetric_obj_ids": facts["symmetric_obj_ids"],
            "model_tpath": join(models, "obj_{obj_id:06d}.ply"), "models_info_path": join(models, "models_info.json")}

def get_split_params(datasets_path, dataset_name, split, split_type=None):
    if dataset_name != facts["name"]:
        return _split(datasets_path, dataset_name, split, split_type)
    # the layout of a classic BOP dataset, taken from the toolkit itself (TUD-L), re-rooted at ours
    p = _split(datasets_path, "tudl", split, split_type)
    old, new = join(datasets_path, "tudl"), join(datasets_path, dataset_name)
    p = {k: (new + v[len(old):] if isinstance(v, str) and v.startswith(old) else v) for k, v in p.items()}
    key = split + ("_" + split_type if split_type else "")
    s = facts["splits"].get(key)
    if s is None:
        raise ValueError("datagen dataset %s has no split %s (it has %s)" % (dataset_name, key, sorted(facts["splits"])))
    p.update(name=dataset_name, scene_ids=s["scene_ids"], im_size=tuple(facts["im_size"]),
             depth_range=tuple(s["depth_range"]), azimuth_range=None, elev_range=None,
             supported_error_types=["ad", "add", "adi", "vsd", "mssd", "mspd", "cus", "proj"])
    for k, ext in (("rgb_tpath", s["rgb_ext"]), ("depth_tpath", ".png")):
        p[k] = os.path.splitext(p[k])[0] + ext
    return p

dp.get_model_params, dp.get_split_params = get_model_params, get_split_params
script = sys.argv[1]
sys.argv = sys.argv[1:]
sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
runpy.run_path(script, run_name="__main__")
'''


def toolkit_facts(root: Path, name: str) -> dict:
    """What the toolkit's dataset table says about a dataset, read from the dataset's own files."""
    root = Path(root)
    info = read_json(root / "models" / "models_info.json")
    cam = read_json(root / "camera.json")
    splits = {}
    for split in list_splits(root):
        scenes = list_scenes(root / split)
        zs, ext = [], ".png"
        for sd in scenes:
            gt = read_json(sd / "scene_gt.json")
            zs += [i["cam_t_m2c"][2] for insts in gt.values() for i in insts]
            first = next(iter(sorted((sd / "rgb").glob("*"))), None) if (sd / "rgb").is_dir() else None
            ext = first.suffix if first is not None else ext
        splits[split] = {"scene_ids": [int(sd.name) for sd in scenes], "rgb_ext": ext,
                         "depth_range": [min(zs), max(zs)] if zs else [0.0, 0.0]}
    return {"name": name, "obj_ids": sorted(int(k) for k in info),
            "symmetric_obj_ids": sorted(int(k) for k, v in info.items()
                                        if v.get("symmetries_discrete") or v.get("symmetries_continuous")),
            "im_size": [int(cam["width"]), int(cam["height"])], "splits": splits}


def run_toolkit(dataset: str | Path, toolkit: str | Path, name: str, script: str, args: list[str],
                python: str | None = None) -> int:
    """Run a toolkit script (path, or a name under TOOLKIT/scripts) on DATASET registered as NAME."""
    dataset, toolkit = Path(dataset).resolve(), Path(toolkit).resolve()
    if not re.fullmatch(r"[a-z][a-z0-9]*", name):
        raise DatagenError(f"--name '{name}': lowercase letters and digits only (BOP result files are named "
                           f"METHOD_DATASET-SPLIT.csv)")
    if not (toolkit / "bop_toolkit_lib" / "dataset_params.py").is_file():
        raise DatagenError(f"--toolkit {toolkit}: no bop_toolkit_lib/dataset_params.py there; give the folder of a "
                           f"bop_toolkit checkout")
    path = Path(script) if Path(script).is_file() else toolkit / "scripts" / script
    if not path.is_file():
        raise DatagenError(f"{script}: no such script (give a path or a name in {toolkit / 'scripts'})")
    if not (dataset / "models" / "models_info.json").is_file():
        raise DatagenError(f"{dataset}: models/models_info.json not found; not a BOP dataset root")
    if not (dataset / "models_eval").is_dir():
        raise DatagenError(f"{dataset}: models_eval/ not found (the toolkit's evaluation reads it); datasets "
                           f"written by this datagen have it: re-create the dataset")
    facts = toolkit_facts(dataset, name)
    with tempfile.TemporaryDirectory(prefix="datagen_bop_") as tmp:
        os.symlink(dataset, Path(tmp) / name)
        env = dict(os.environ, BOP_PATH=tmp, DATAGEN_BOP_FACTS=json.dumps(facts),
                   PYTHONPATH=os.pathsep.join([str(toolkit)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        env.setdefault("BOP_RESULTS_PATH", str(Path.cwd()))
        env.setdefault("BOP_EVAL_PATH", str(Path.cwd() / "bop_eval"))
        env.setdefault("BOP_OUTPUT_PATH", str(Path.cwd() / "bop_output"))
        # the script takes Ctrl-C itself: datagen's CLI blocks SIGINT in its threads, and children inherit that
        return subprocess.call([python or sys.executable, "-c", BOOTSTRAP, str(path), *args], env=env,
                               preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT}))
