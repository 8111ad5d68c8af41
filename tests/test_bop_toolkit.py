"""`datagen bop-toolkit`: the toolkit's scripts see a datagen dataset under a name of its own.

The real toolkit is not a dependency (docs/export-and-trainers.md: which of its scripts were run, and
what they printed); here a stand-in `bop_toolkit_lib.dataset_params` with the toolkit's behaviour (a table of known
names, TUD-L's classic layout, ValueError for other names) checks what the registration answers.
"""
from __future__ import annotations

import json
import textwrap

import pytest

from datagen.bop.toolkit import run_toolkit
from datagen.errors import DatagenError

STAND_IN = '''
from os.path import join

def get_model_params(datasets_path, dataset_name, model_type=None):
    raise ValueError("Unknown BOP dataset ({}).".format(dataset_name))

def get_split_params(datasets_path, dataset_name, split, split_type=None):
    if dataset_name != "tudl":
        raise ValueError("Unknown BOP dataset ({}).".format(dataset_name))
    base = join(datasets_path, dataset_name)
    sp = join(base, split + ("_" + split_type if split_type else ""))
    ext = ".jpg" if split_type == "pbr" else ".png"
    return {"name": dataset_name, "split": split, "split_type": split_type, "base_path": base, "split_path": sp,
            "scene_ids": list(range(50)) if split_type == "pbr" else [1, 2, 3], "im_size": (640, 480),
            "depth_range": None, "rgb_tpath": join(sp, "{scene_id:06d}", "rgb", "{im_id:06d}" + ext),
            "depth_tpath": join(sp, "{scene_id:06d}", "depth", "{im_id:06d}.png"),
            "scene_gt_tpath": join(sp, "{scene_id:06d}", "scene_gt.json"),
            "mask_visib_tpath": join(sp, "{scene_id:06d}", "mask_visib", "{im_id:06d}_{gt_id:06d}.png")}
'''

SCRIPT = '''
import json, os, sys
from bop_toolkit_lib import dataset_params as dp
root = os.environ["BOP_PATH"]
s = dp.get_split_params(root, "dgtiny", "train", "pbr")
m = dp.get_model_params(root, "dgtiny", "eval")
paths = {k: v.format(scene_id=s["scene_ids"][0], im_id=0, gt_id=0) for k, v in s.items() if k.endswith("_tpath")}
paths["model"] = m["model_tpath"].format(obj_id=m["obj_ids"][0])
try:
    dp.get_split_params(root, "other", "test")
    unknown = "answered"
except ValueError:
    unknown = "ValueError"
print(json.dumps({"split": {k: s[k] for k in ("name", "scene_ids", "im_size", "depth_range")}, "unknown": unknown,
                  "model": {k: m[k] for k in ("obj_ids", "symmetric_obj_ids")}, "exist": {k: os.path.isfile(v)
                  for k, v in paths.items()}, "argv": sys.argv[1:]}))
'''


@pytest.mark.slow
def test_a_dataset_is_registered_for_the_toolkit_scripts(tiny_dataset, tmp_path, capfd):
    tk = tmp_path / "bop_toolkit"
    (tk / "bop_toolkit_lib").mkdir(parents=True)
    (tk / "bop_toolkit_lib" / "__init__.py").write_text("")
    (tk / "bop_toolkit_lib" / "dataset_params.py").write_text(textwrap.dedent(STAND_IN))
    (tk / "scripts").mkdir()
    (tk / "scripts" / "show.py").write_text(textwrap.dedent(SCRIPT))
    assert run_toolkit(tiny_dataset, tk, "dgtiny", "show.py", ["--flag=1"]) == 0
    out = json.loads(capfd.readouterr().out.strip().splitlines()[-1])
    info = json.loads((tiny_dataset / "models" / "models_info.json").read_text())
    sym = sorted(int(k) for k, v in info.items() if v.get("symmetries_discrete") or v.get("symmetries_continuous"))
    assert out["split"]["name"] == "dgtiny" and out["split"]["scene_ids"] == [0, 1]
    assert out["split"]["im_size"] == [160, 120] and out["split"]["depth_range"][0] > 0
    assert out["model"] == {"obj_ids": sorted(int(k) for k in info), "symmetric_obj_ids": sym} and sym
    assert all(out["exist"].values()), out["exist"]  # rgb (png, not the pbr default jpg), depth, gt, masks, models_eval
    assert out["unknown"] == "ValueError" and out["argv"] == ["--flag=1"]
    with pytest.raises(DatagenError, match="lowercase letters and digits"):
        run_toolkit(tiny_dataset, tk, "dg_tiny", "show.py", [])
    with pytest.raises(DatagenError, match="no bop_toolkit_lib/dataset_params.py"):
        run_toolkit(tiny_dataset, tmp_path, "dgtiny", "show.py", [])
    with pytest.raises(DatagenError, match="no such script"):
        run_toolkit(tiny_dataset, tk, "dgtiny", "nope.py", [])
