"""ZebraPose: the registration of an exported dataset (dataset info, config, patches) and its TRAINING.md."""
from __future__ import annotations

import json
from pathlib import Path

from ..bop.dataset import BopDataset, open_dataset

from . import templating as T

# ZebraPose (github suyz526/ZebraPose): what the generated files are checked against. Its config parser takes
# `key = value` lines (no inline comments, no None), train.py/test.py read the keys below without defaults, and
# tools_for_BOP/common_dataset_info.py accepts only the dataset names it hard-codes.
ZEBRAPOSE_COMMIT = "1cb0a1c"
ZP_BATCH = 32  # their config_BOP batch size
ZP_VISIB = 0.2  # train_obj_visible_theshold: bop_io keeps training instances with visib_fract above it
ZP_BOP = "../datasets/BOP_DATASETS"  # relative to ZebraPose's zebrapose/ folder, where train.py and test.py run
# the last line of tools_for_BOP/common_dataset_info.py at 1cb0a1c (line 197, no newline at the end of the file)
_ZP_INFO_LAST = '    return eval("{}_obj_name_obj_id".format(dataset_name)), eval("{}_symmetry_obj".format(dataset_name))'
_ZP_INFO_LINE = 197
# test.py at 1cb0a1c calls the ICP refiner on every successful pose, but imports it (and reads the image size
# it needs) only with --use_icp True: without it the first pose raises NameError: read_depth.
_ZP_TEST_ICP = [
    "depth_image = read_depth(test_depth_files[obj_id][batch_idx])",
    "if dataset_name == 'ycbv' or dataset_name == 'tless':",
    "    depth_image = depth_image * 0.1",
    "full_mask = compute_original_mask(Bbox, test_img.shape[0], test_img.shape[1], pred_masks[counter])",
    "R_refined, t_refined = icp_refiner.refine_poses(t_predict*0.1, R_predict, full_mask, depth_image, "
    "cam_K.cpu().detach().numpy())",
    "R_predict = R_refined",
    "t_predict = t_refined*10.",
    "t_predict = t_predict.reshape((3,1))",
]


def zebrapose_facts(dataset: Path | BopDataset, names: dict[int, str], scene_ids: dict, facts: dict) -> dict:
    """What the ZebraPose files depend on: splits, training instances per object (as bop_io counts them),
    whether a test image holds an object twice (test.py takes one box per object and image), twin test splits."""
    ds = open_dataset(dataset)
    train = [s for s in scene_ids if s.startswith("train")]
    tests = [s for s in scene_ids if s.startswith("test")]
    counts = {i: 0 for i in names}
    for sid in scene_ids.get(train[0], []) if train else []:
        sd = ds.root / train[0] / f"{sid:06d}"
        gt, info = ds.gt(sd), ds.gt_info(sd)
        for k, insts in gt.items():
            for g, inf in zip(insts, info[k]):
                if inf["visib_fract"] > ZP_VISIB:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
    targets = {}
    for s in tests:
        targets[s] = ds.targets(s)
    main = "test" if targets.get("test") is not None else None
    # ZebraPose reads <root>/test_targets_bop19.json whatever test_folder is: other splits only when theirs agree
    test_splits = [s for s in tests if main and targets[s] == targets[main]]
    trainable = [i for i in sorted(names) if counts[i] >= 2]
    smallest = min((counts[i] for i in trainable), default=ZP_BATCH)
    return {"train": train[0] if train else "train_pbr", "second": train[1] if len(train) > 1 else None,
            "tests": test_splits, "other_tests": [s for s in tests if s not in test_splits], "counts": counts,
            "batch": min(ZP_BATCH, smallest), "untrainable": [i for i in sorted(names) if i not in trainable],
            "multi": any(t["inst_count"] > 1 for s in test_splits for t in targets[s]),
            "sym": [names[i] for i in sorted(facts["sym"])]}


def zebrapose_info(name: str, names: dict[int, str], facts: dict) -> str:
    ids = sorted(names)
    sym = sorted(names[i] for i in facts["sym"])
    return T.fill(T.template("zebrapose_info.py"), NAME=name, OBJ_NAME_OBJ_ID=json.dumps({names[i]: i for i in ids}),
                SYMMETRY_OBJ=json.dumps(sym) if sym else "[]")


def zebrapose_config(name: str, zf: dict, test_split: str | None = "test") -> str:
    """exp_NAME_BOP.txt: every key train.py, test.py and test_vivo.py read; paths relative to their zebrapose/."""
    train = zf["train"]
    det = f"{ZP_BOP}/{name}/{test_split}/test_bboxes/oracle_{name}_{test_split}.json" if test_split else "none"
    batch_note = []
    if zf["batch"] < ZP_BATCH:
        low = ", ".join(f"obj_id {i}: {n}" for i, n in sorted(zf["counts"].items()) if n < ZP_BATCH)
        batch_note = [f"# batch_size lowered from {ZP_BATCH}: training instances with visib_fract > {ZP_VISIB} "
                      f"({low}); train.py drops incomplete batches"]
    return T.fill(T.template("zebrapose_config.txt"), NAME=name, COMMIT=ZEBRAPOSE_COMMIT, BOP=ZP_BOP, TRAIN=train,
                BOP_CHALLENGE=str(test_split is not None), TEST=test_split or train, VISIB=str(ZP_VISIB),
                BATCH_NOTE=batch_note, BATCH=str(zf["batch"]), DETECTIONS=det)


def _zp_new_file(path: str, text: str) -> str:
    lines = text.splitlines()
    return (f"diff --git a/{path} b/{path}\nnew file mode 100644\n--- /dev/null\n+++ b/{path}\n"
            f"@@ -0,0 +1,{len(lines)} @@\n" + "".join(f"+{ln}\n" for ln in lines))


def zebrapose_configs(name: str, zf: dict) -> dict[str, str]:
    """Config file name -> text: one for training (and test), one more per twin test split."""
    first = zf["tests"][0] if zf["tests"] else None
    out = {f"exp_{name}_BOP.txt": zebrapose_config(name, zf, first)}
    for s in zf["tests"][1:]:
        out[f"exp_{name}_BOP_{s}.txt"] = zebrapose_config(name, zf, s)
    return out


def zebrapose_patch(name: str, names: dict[int, str], zf: dict) -> str:
    """`git apply`-able in ZebraPose at 1cb0a1c, and after other datagen exports' patches: appends the dataset's
    entries and a get_obj_info() that accepts it and hands every other name to the previous one (its last line is
    the file's last line again, so the next patch finds the same end), and adds the config files."""
    ids = sorted(names)
    sym = json.dumps(zf["sym"]).replace('"', "'")
    objs = ", ".join(f"'{names[i]}': {i}" for i in ids)
    # two empty lines after their last line, then the template, which ends with their last line again
    new = ["", ""] + T.fill(T.template("zebrapose_info_patch.py"), NAME=name, OBJ_NAME_OBJ_ID=f"{{{objs}}}",
                          SYMMETRY_OBJ=sym).splitlines()
    if new[-1] != _ZP_INFO_LAST:
        raise ValueError(f"templates/zebrapose_info_patch.py must end with their last line {_ZP_INFO_LAST!r}")
    f = "zebrapose/tools_for_BOP/common_dataset_info.py"
    text = (f"diff --git a/{f} b/{f}\n--- a/{f}\n+++ b/{f}\n@@ -{_ZP_INFO_LINE} +{_ZP_INFO_LINE},{len(new) + 1} @@\n"
            f"-{_ZP_INFO_LAST}\n\\ No newline at end of file\n+{_ZP_INFO_LAST}\n"
            + "".join(f"+{ln}\n" for ln in new) + "\\ No newline at end of file\n")
    for fname, cfg in zebrapose_configs(name, zf).items():
        text += _zp_new_file(f"zebrapose/config/config_BOP/{name}/{fname}", cfg)
    return text


def zebrapose_fixes_patch() -> str:
    """Dataset-independent fixes of ZebraPose at 1cb0a1c. test.py: ICP only with --use_icp True (see _ZP_TEST_ICP),
    and compute_auc_posecnn() returns a numpy nan (test.py calls .item() on it; a float nan raised AttributeError
    at the end of any run without a pose within 10 cm). test_vivo.py: reads scene_camera.json of every entry of
    the test folder, so skip entries that are no scene (test/test_bboxes/, where the oracle detections are)."""
    f = "zebrapose/test.py"
    pad = " " * 16
    head = f"{pad}# add icp refinement and replace R_predict, t_predict"
    old = "".join(f"-{pad}{ln}\n" for ln in _ZP_TEST_ICP)
    new = (f"+{pad}if configs['use_icp']:  # datagen export: the refiner exists only with --use_icp True\n"
           + "".join(f"+{pad}    {ln}\n" for ln in _ZP_TEST_ICP))
    n = len(_ZP_TEST_ICP)
    return (f"diff --git a/{f} b/{f}\n--- a/{f}\n+++ b/{f}\n"
            "@@ -60,3 +60,3 @@\n     if len(ids) == 0 or ids.sum() == 0:\n-        return np.nan\n"
            "+        return np.float64(np.nan)  # datagen export: test.py calls .item() on it\n     rec = d\n"
            f"@@ -283,{n + 2} +283,{n + 3} @@\n {head}\n{old}{new} \n"
            "diff --git a/zebrapose/test_vivo.py b/zebrapose/test_vivo.py\n--- a/zebrapose/test_vivo.py\n"
            "+++ b/zebrapose/test_vivo.py\n@@ -139,2 +139,4 @@\n     for scene_id in os.listdir(bop_test_folder):\n"
            '+        if not os.path.isfile(os.path.join(bop_test_folder, scene_id, "scene_camera.json")):\n'
            "+            continue  # datagen export: not a scene (test/test_bboxes/ holds the oracle detections)\n"
            '         current_dir = bop_test_folder+"/"+scene_id\n')


def zebrapose_howto(name: str, names: dict[int, str], zf: dict) -> str:
    train_objs = [names[i] for i in sorted(names) if i not in zf["untrainable"]]
    sym = zf["sym"]
    cfg = f"config/config_BOP/{name}/exp_{name}_BOP.txt"
    ck = f"../output/checkpoints/exp_{name}_BOP"
    fix = f"$EXPORT/zebrapose/zebrapose_{ZEBRAPOSE_COMMIT}_fixes.patch"
    objs_txt = ", ".join(f"{names[i]} (obj_id {i}{', symmetric' if names[i] in sym else ''})" for i in sorted(names))
    trains = "\n".join(["cd $ZP/zebrapose"] + [f"python train.py --cfg {cfg} --obj_name {o}" for o in train_objs])
    notes = []
    if zf["untrainable"]:
        notes.append("- Not trainable (fewer than 2 training instances with visib_fract > 0.2, train.py would find no "
                     "batch): " + ", ".join(names[i] for i in zf["untrainable"]) + ".")
    if zf["batch"] < ZP_BATCH:
        notes.append(f"- `batch_size = {zf['batch']}` (not {ZP_BATCH}): the smallest object has only that many "
                     "training instances,\n  and train.py drops incomplete batches (with none it loops forever, silent).")
    if zf["second"]:
        notes.append(f"- Trained on `{zf['train']}` only. To mix in `{zf['second']}` (labels in `{zf['second']}_GT/`), "
                     f"set\n  `training_data_folder_2 = {zf['second']}` in the config (`second_dataset_ratio` of each batch).")
    if zf["tests"]:
        script = "test_vivo.py" if zf["multi"] else "test.py"
        blocks = []
        for k, t in enumerate(zf["tests"]):
            ev = f"$ZP/output/eval/{name}-{t}"
            tcfg = cfg if k == 0 else f"config/config_BOP/{name}/exp_{name}_BOP_{t}.txt"
            runs = "\n".join(f"TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 python {script} --cfg {tcfg} --obj_name {o} "
                             f"--ckpt_file {ck}{o}/best_score/* --ignore_bit 0 --eval_output_path {ev}/"
                             for o in train_objs)
            blocks.append(f"{runs}\n(cd {ev}/pose_result_bop && (head -q -n 1 {name}_*.csv | head -n 1; "
                          f"tail -q -n +2 {name}_*.csv) > ../zebrapose_{name}-{t}.csv)\n"
                          f"datagen evaluate --dataset $EXPORT --split {t} --results {ev}/zebrapose_{name}-{t}.csv")
        vivo = ("test_vivo.py: some test images hold an object more than once, and test.py takes one box per\n"
                "object and image (test_vivo.py takes every box)." if zf["multi"] else
                "Each object is at most once in a test image, so test.py (one box per object and image) is right;\n"
                "test_vivo.py takes the same arguments.")
        splits = " and ".join(f"`{t}`" for t in zf["tests"])
        test_md = f'''## 5. Test with the oracle detections, merge, evaluate

One run per object and test split ({splits}; `best_score/` holds one file, the best checkpoint), then the
per-object CSVs merged and evaluated:

```
cd $ZP/zebrapose
{chr(10).join(blocks)}
```

{vivo}
`TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`: with torch >= 2.6 `torch.load` refuses their checkpoints (they hold
numpy scalars); older torch ignores it. No `--use_icp True`: their ICP needs their C++ renderer and scales
depth for ycbv/tless only (datagen depth is in units of camera.json `depth_scale`). The merge is not
`tools_for_BOP/merge_csv.py`: that writes a UTF-8 BOM, and run twice it merges its own output again.
'''
    else:
        test_md = ("## 5. Test\n\nThis export has no test split: train.py validates on the training folder "
                   "(`bop_challange = False`, ground-truth boxes), and there is nothing for test.py.\n")
    if zf["other_tests"]:
        test_md += ("\nNot covered: " + ", ".join(f"`{s}`" for s in zf["other_tests"]) + " (ZebraPose reads "
                    "`test_targets_bop19.json` for every test folder, and these splits have other targets).\n")
    note_md = ("\n" + "\n".join(notes) + "\n") if notes else ""
    sym_line = ("Symmetric here (models_info symmetries): " + ", ".join(sym) + ".") if sym else \
        "No object here is symmetric."
    return T.fill(T.template("zebrapose_training.md"), NAME=name, COMMIT=ZEBRAPOSE_COMMIT, OBJECTS=objs_txt,
                FIXES_PATCH=fix, CONFIG=cfg, CONFIG_MORE=" (and one per twin test split)" if len(zf["tests"]) > 1 else "",
                SYMMETRIC=sym_line, TRAIN_COMMANDS=trains, NOTES=note_md, TEST_STEPS=test_md)
