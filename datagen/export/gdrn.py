"""GDR-Net and GDRNPP: the registration of an exported dataset (ref module, dataset module, config, one
`git apply` patch) and its TRAINING.md."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ..bop.dataset import BopDataset, open_dataset

from . import templating as T

# base classes per trainer: (module, class, the ref name the class hard-codes)
BASES = {
    "gdrnet": {"pbr": ("lm_pbr", "LM_PBR_Dataset", "lm_full"), "test": ("ycbv_bop_test", "YCBV_BOP_TEST_Dataset", "ycbv")},
    "gdrnpp": {"pbr": ("lm_pbr", "LM_PBR_Dataset", "lm_full"), "test": ("lmo_bop_test", "LMO_BOP_TEST_Dataset", "lmo_full")},
}

# Where the patch goes in each trainer, at the commit it was written against: the files it touches, the
# line each insertion goes right above (with the line number there, for the hunk header; `git apply`
# finds the anchor if the file has moved on) and the config it extends.
TRAINERS = {
    "gdrnpp": dict(
        title="GDRNPP", repo="shanice-l/gdrnpp_bop2022", commit="b80383b",
        factory="core/gdrn_modeling/datasets/dataset_factory.py", factory_at=63,
        factory_import="from core.gdrn_modeling.datasets import {mod}",
        test_utils="core/gdrn_modeling/engine/test_utils.py", ref_key_at=156, ntop_at=365,
        params_at=(94, 132, 400), vsd_at=59,
        unknown='        raise ValueError("Unknown BOP dataset ({}).".format(dataset_name))',
        config_base="../lmo_pbr/convnext_a6_AugCosyAAEGray_BG05_mlL1_DMask_amodalClipBox_classAware_lmo.py",
        scripts="core/gdrn_modeling", heads="MODEL.POSE_NET", regions="MODEL.POSE_NET.GEO_HEAD.NUM_REGIONS",
        loader="core/gdrn_modeling/datasets/data_loader.py",
        req_fails="mmcv-full fails to build: \"Failed to build 'mmcv-full' when getting requirements to build wheel\"",
        # what main_gdrn.py imports at start and their train loader at the first sample (imgaug), tested on 3.10
        deps='"mmcv<2" "timm==0.6.7" "PyOpenGL==3.1.7" "pyassimp==4.1.3" einops fairscale imageio imgaug loguru '
             'numba opencv-python pypng scikit-image scipy setproctitle six termcolor transforms3d',
        guards=[]),
    "gdrnet": dict(
        title="GDR-Net", repo="THU-DA-6D-Pose-Group/GDR-Net", commit="1be9fe7",
        factory="core/gdrn_modeling/dataset_factory.py", factory_at=16,
        factory_import="from .datasets import {mod}",
        test_utils="core/gdrn_modeling/test_utils.py", ref_key_at=140, ntop_at=265,
        params_at=(93, 111, 346), vsd_at=57,
        unknown='        raise ValueError("Unknown BOP dataset.")',
        config_base="../lmo/a6_cPnP_AugAAETrunc_BG0.5_lmo_real_pbr0.1_40e.py",
        scripts="core/gdrn_modeling", heads="MODEL.CDPN.ROT_HEAD", regions="MODEL.CDPN.ROT_HEAD.NUM_REGIONS",
        loader="core/gdrn_modeling/data_loader.py",
        req_fails="\"No matching distribution found for fastfunc\"",
        deps='"mmcv<2" imageio imgaug loguru numba opencv-python pypng scikit-image scipy setproctitle six termcolor '
             'transforms3d',
        # their dataset_factory imports lm_dataset_d2, which opens LM's image-set files at import time
        guards=[("core/gdrn_modeling/datasets/lm_dataset_d2.py", 546,
                 ["        im_ids = []", '        with open(cur_ann_file, "r") as f:'],
                 ["        if not osp.isfile(cur_ann_file):{tag}: LM's image sets, there only with LM",
                  "            continue"],
                 "skips LM's image-set files when LM is not there (their factory imports that module, "
                 "which opens them at import time)")]),
}
PARAMS_FILE = "lib/pysixd/dataset_params.py"
EVAL_SCRIPT = "lib/pysixd/scripts/eval_pose_results_more.py"
VSD_DELTA_MM = 15  # BOP's VSD misalignment tolerance for every dataset but ITODD
EVAL_ERRORS = "mspd,mssd,ad,reS,teS"  # their lmo config's ERROR_TYPES less vsd (which renders depth)


def _depth_range(ds: BopDataset, scene_ids: dict) -> tuple[float, float]:
    """Object distances (m) over the dataset, widened for the renderers' clip planes."""
    zs = []
    for split, ids in scene_ids.items():
        for sid in ids:
            gt = ds.gt(ds.root / split / f"{sid:06d}")
            zs += [inst["cam_t_m2c"][2] for insts in gt.values() for inst in insts]
    if not zs:
        return 0.1, 6.0
    return round(max(0.01, 0.5 * min(zs) / 1000.0), 3), round(2.0 * max(zs) / 1000.0, 3)


def dataset_facts(dataset: Path | BopDataset, scene_ids: dict, cam: dict) -> dict:
    """What every snippet needs from the export, read once: models_info, symmetric ids, clip planes,
    image size (width, height)."""
    ds = open_dataset(dataset)
    info = ds.models_info()
    sym = sorted(int(k) for k, v in info.items() if v.get("symmetries_discrete") or v.get("symmetries_continuous"))
    return {"info": info, "sym": sym, "depth": _depth_range(ds, scene_ids),
            "im_size": (int(cam["width"]), int(cam["height"]))}


def input_sizes(im_size: tuple[int, int]) -> dict:
    """Their INPUT sizes for images of `im_size` (width, height). Their loaders resize every image with
    detectron2's ResizeShortestEdge(MIN_SIZE, MAX_SIZE) before cutting the crops, while the exported
    `xyz_crop` boxes are in the image's own pixels; the lmo config's 480/640 scale a 320x240 export 2x,
    so the targets miss their objects (empty visible masks, zero coordinate losses). The short and long
    side of the image itself make the resize the identity at any resolution."""
    short, long = min(im_size), max(im_size)
    return {"MIN_SIZE_TRAIN": (short,), "MAX_SIZE_TRAIN": long, "MIN_SIZE_TEST": short, "MAX_SIZE_TEST": long}


def ref_module(root: Path, name: str, names: dict[int, str], scene_ids: dict, cam: dict, facts: dict) -> str:
    info = facts["info"]
    ids = sorted(names)
    diam = [round(float(info[str(i)]["diameter"]), 4) for i in ids]
    sym = facts["sym"]
    tex = {i: (root / "models" / f"obj_{i:06d}.png").is_file() for i in ids}
    znear, zfar = facts["depth"]
    K = [[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]]
    scenes = {f"{s}_scenes": v for s, v in scene_ids.items()}
    tex_list = ", ".join(f'osp.join(model_dir, "obj_{i:06d}.png")' if tex[i] else "None" for i in ids)
    return T.fill(T.template("gdrn_ref.py"), NAME=name, SCENE_LISTS=[f"{k} = {v}" for k, v in scenes.items()] or [""],
                ID2OBJ=repr({i: names[i] for i in ids}), SYM_OBJ_IDS=str(sym), TEXTURE_PATHS=tex_list,
                DIAMETERS=str(diam), WIDTH=str(int(cam["width"])), HEIGHT=str(int(cam["height"])),
                ZNEAR=str(znear), ZFAR=str(zfar), CAMERA_MATRIX=str(K),
                DEPTH_FACTOR=repr(1000.0 / float(cam["depth_scale"])))


def dataset_module(trainer: str, name: str, scene_ids: dict, cam: dict) -> str:
    pbr_mod, pbr_cls, pbr_alias = BASES[trainer]["pbr"]
    test_mod, test_cls, test_alias = BASES[trainer]["test"]
    train_splits = [s for s in scene_ids if s.startswith("train")]
    test_splits = _test_splits(scene_ids)
    entries = []
    for s in train_splits:
        entries.append(f'''    "{name}_{s}": dict(
        name="{name}_{s}", objs=ref.{name}.objects, scene_ids={scene_ids[s]},
        dataset_root=osp.join(_ROOT, "{s}"), models_root=osp.join(_ROOT, "models"),
        xyz_root=osp.join(_ROOT, "{s}/xyz_crop"), scale_to_meter=0.001, with_masks=True, with_depth=True,
        height={int(cam["height"])}, width={int(cam["width"])}, cache_dir=_CACHE,
        use_cache=True, num_to_load=-1, filter_invalid=True, ref_key="{name}"),''')
    for s in test_splits:
        ann = "test_targets_bop19.json" if s == "test" else f"{s}_targets_bop19.json"
        entries.append(f'''    "{name}_bop_{s}": dict(
        name="{name}_bop_{s}", objs=ref.{name}.objects, ann_file=osp.join(_ROOT, "{ann}"),
        dataset_root=osp.join(_ROOT, "{s}"), models_root=osp.join(_ROOT, "models"), scale_to_meter=0.001,
        with_masks=True, with_depth=True, height={int(cam["height"])}, width={int(cam["width"])},
        cache_dir=_CACHE, use_cache=True, num_to_load=-1, filter_invalid=False,
        ref_key="{name}"),''')
    splits = "\n".join(entries)
    key = hashlib.sha256(splits.encode()).hexdigest()[:12]  # the scenes and settings these dicts are made of
    return T.fill(T.template("gdrn_dataset.py"), TRAINER=trainer, NAME=name, FACTORY=TRAINERS[trainer]["factory"],
                TRAIN_SPLITS=", ".join(f"{name}_{s}" for s in train_splits) or "none",
                TEST_SPLITS=", ".join(f"{name}_bop_{s}" for s in test_splits) or "none",
                CACHE_KEY=key, PBR_MODULE=pbr_mod, PBR_CLASS=pbr_cls, PBR_ALIAS=pbr_alias, TEST_MODULE=test_mod,
                TEST_CLASS=test_cls, TEST_ALIAS=test_alias, SPLITS=splits.split("\n"))


def _test_splits(scene_ids: dict) -> list[str]:
    """The BOP test splits, markerless `test` first."""
    return sorted((s for s in scene_ids if s.startswith("test")), key=lambda s: (s != "test", s))


def _tup(items) -> str:
    """A Python tuple literal with double-quoted strings, as their configs write them."""
    items = [json.dumps(x) for x in items]
    return "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")"


def _split_and_type(split: str) -> tuple[str, str]:
    """BOP's (split, split_type) of a split folder: test_marker -> ("test", "marker")."""
    head, _, kind = split.partition("_")
    return head, kind


def config_module(trainer: str, name: str, names: dict[int, str], scene_ids: dict, facts: dict,
                  fps_count: int) -> str:
    """configs/gdrn/NAME/NAME.py: their lmo config with our datasets, class count, regions and BOP names."""
    t = TRAINERS[trainer]
    tests = _test_splits(scene_ids)
    first = tests[0] if tests else "test"
    train = tuple(f"{name}_{s}" for s in scene_ids if s.startswith("train"))
    test = tuple(f"{name}_bop_{s}" for s in tests[:1])
    dets = tuple(f"datasets/BOP_DATASETS/{name}/{s}/test_bboxes/oracle_{name}_{s}.json" for s in tests[:1])
    sym = [names[i] for i in facts["sym"]]
    split, split_type = _split_and_type(first)
    targets = "test_targets_bop19.json" if first == "test" else f"{first}_targets_bop19.json"
    w, h = facts["im_size"]
    sizes = {k: repr(v) for k, v in input_sizes(facts["im_size"]).items()}
    others = [f"{name}_bop_{s}" for s in tests[1:]]
    note = [f"    # other test splits: {', '.join(others)} (set VAL.SPLIT_TYPE and VAL.TARGETS_FILENAME with them)"] \
        if others else []
    return T.fill(T.template(f"{trainer}_config.py"), TITLE=t["title"], NAME=name, CONFIG_BASE=t["config_base"],
                OBJECTS=", ".join(f"{i} {names[i]}" for i in sorted(names)), WIDTH=str(w), HEIGHT=str(h), **sizes,
                TRAIN=_tup(train), TEST=_tup(test), OTHER_TESTS=note, DET_FILES_TEST=_tup(dets),
                SYM_OBJS=json.dumps(sym), NUM_CLASSES=str(len(names)), NUM_REGIONS=str(fps_count), SPLIT=split,
                SPLIT_TYPE=split_type, TARGETS_FILENAME=targets, ERROR_TYPES=EVAL_ERRORS)


def _split_entries(name: str, scene_ids: dict, cam: dict, facts: dict) -> list[str]:
    """The `elif dataset_name == NAME:` block of get_split_params (split "test" + type "marker" = test_marker)."""
    znear, zfar = facts["depth"]
    scenes = ", ".join(f'"{s}": {v}' for s, v in scene_ids.items())
    return [f'    elif dataset_name == "{name}":  # {name}.patch (datagen export)',
            f'        p["scene_ids"] = {{{scenes}}}.get(split + ("_" + split_type if split_type else ""), [])',
            f'        p["im_size"] = ({int(cam["width"])}, {int(cam["height"])})',
            '        if split == "test":',
            f'            p["depth_range"] = ({znear * 1000:.1f}, {zfar * 1000:.1f})  # mm',
            '            p["azimuth_range"] = (0, 2 * math.pi)',
            '            p["elev_range"] = (-0.5 * math.pi, 0.5 * math.pi)',
            '']


def _new_file(path: str, text: str) -> list[str]:
    lines = text.splitlines()
    return [f"diff --git a/{path} b/{path}", "new file mode 100644", "--- /dev/null", f"+++ b/{path}",
            f"@@ -0,0 +1,{len(lines)} @@"] + ["+" + ln for ln in lines]


def _insertions(path: str, hunks: list[tuple[int, list[str], list[str]]]) -> list[str]:
    """Hunks that insert `added` right above the `anchor` lines (old line number `at`), in file order."""
    out = [f"diff --git a/{path} b/{path}", f"--- a/{path}", f"+++ b/{path}"]
    shift = 0
    for at, anchor, added in hunks:
        out.append(f"@@ -{at},{len(anchor)} +{at + shift},{len(anchor) + len(added)} @@")
        out += ["+" + ln for ln in added] + [" " + ln for ln in anchor]
        shift += len(added)
    return out


def patch_files(trainer: str, name: str) -> dict[str, str]:
    """Where the patch puts the generated modules: export file -> trainer path."""
    return {f"{trainer}/ref_{name}.py": f"ref/{name}.py",
            f"{trainer}/{name}_datagen.py": f"core/gdrn_modeling/datasets/{name}_datagen.py",
            f"{trainer}/config_{name}.py": f"configs/gdrn/{name}/{name}.py"}


def trainer_patch(trainer: str, name: str, names: dict[int, str], scene_ids: dict, cam: dict, facts: dict,
                  new_files: dict[str, str]) -> str:
    """The unified diff `git apply` takes in the trainer's checkout: `new_files` (path -> text), and the
    lines their dataset factory, dataset_params, test utilities and BOP evaluation script need."""
    t = TRAINERS[trainer]
    mod = f"{name}_datagen"
    tag = f"  # {name}.patch (datagen export)"
    a_obj, a_sym, a_split = t["params_at"]
    out: list[str] = []
    for path, text in new_files.items():
        out += _new_file(path, text)
    out += _insertions(t["factory"], [(t["factory_at"], ["logger = logging.getLogger(__name__)"],
                                       [t["factory_import"].format(mod=mod) + tag,
                                        f'_DSET_MOD_NAMES.append("{mod}")', ""])])
    out += _insertions(PARAMS_FILE, [
        (a_obj, ["    }[dataset_name]", "",
                 "    # ID's of objects with ambiguous views evaluated using the ADI pose error"],
         [f'        "{name}": {sorted(names)},{tag}']),
        (a_sym, ["    }[dataset_name]", "", "    # T-LESS includes two types of object models, CAD and reconstructed."],
         [f'        "{name}": {facts["sym"]},{tag}']),
        (a_split, ["    else:", t["unknown"]], _split_entries(name, scene_ids, cam, facts))])
    out += _insertions(t["test_utils"], [
        (t["ref_key_at"], ["    ref_key = ref_key_dict[dataset_name]"],
         [f'    ref_key_dict["{name}"] = "{name}"{tag}',
          f'    __import__("ref.{name}"){tag}']),  # ref/__init__.py stays; their CLI here skips the factory
        (t["ntop_at"], ["    ntop = cfg.VAL.N_TOP"], [f'    vsd_deltas["{name}"] = {VSD_DELTA_MM}{tag}'])])
    vsd_anchor = ["            },", '            "vsd_taus": list(np.arange(0.05, 0.51, 0.05)),']
    out += _insertions(EVAL_SCRIPT, [(t["vsd_at"], vsd_anchor, [f'                "{name}": {VSD_DELTA_MM},{tag}'])])
    for path, at, anchor, added, _ in t["guards"]:
        out += _insertions(path, [(at, anchor, [ln.format(tag=tag) for ln in added])])
    return "\n".join(out) + "\n"


def gdrn_howto(trainer: str, name: str, names: dict[int, str], scene_ids: dict, facts: dict, fps_count: int) -> str:
    t = TRAINERS[trainer]
    tests = _test_splits(scene_ids)
    first = tests[0] if tests else None
    train = [f"{name}_{s}" for s in scene_ids if s.startswith("train")]
    new = patch_files(trainer, name)
    changed = [t["factory"], PARAMS_FILE, t["test_utils"], EVAL_SCRIPT] + [g[0] for g in t["guards"]]
    factory_mod = t["factory"][:-3].replace("/", ".")
    loader_mod = t["loader"][:-3].replace("/", ".")
    # main_gdrn.py's imports (GDRNPP's renderer included), the splits, then one sample as their train loader makes it
    check = (f'python -c \'import core.gdrn_modeling.main_gdrn, mmcv; from detectron2.data import DatasetCatalog; '
             f'from {factory_mod} import register_datasets_in_cfg; from {loader_mod} import GDRN_DatasetFromList; '
             f'cfg = mmcv.Config.fromfile("configs/gdrn/{name}/{name}.py"); register_datasets_in_cfg(cfg); '
             f'[print(n, len(DatasetCatalog.get(n)), "images") for n in cfg.DATASETS.TRAIN + cfg.DATASETS.TEST]; '
             f'ds = GDRN_DatasetFromList(cfg, split="train", lst=DatasetCatalog.get(cfg.DATASETS.TRAIN[0])); '
             f'cfg.INPUT.CHANGE_BG_PROB and print(len(ds._bg_img_paths), "background images"); '
             f'print("a training sample of", len(ds[0]), "fields")\'')
    if trainer == "gdrnpp":
        py_why = ("their renderer (below) does not compile on 3.11 and later, and torch 2.9 and later\n  "
                  "have no wheels for 3.9")
        fix_line = ("\n    cd $GDRN && sed -i '1s/^from collections import Sequence, /from collections.abc import "
                    "Sequence; from collections import /' core/utils/data_utils.py")
        fix_why = ("\n- the `sed` line: their `core/utils/data_utils.py` (imported by `main_gdrn.py`) starts with\n"
                   "  `from collections import Sequence`, which Python 3.10 no longer has (ImportError: cannot import "
                   "name\n  'Sequence' from 'collections'): it imports it from `collections.abc` instead, on the same "
                   "line, so that\n  no line number changes (`git diff` shows it);")
    else:
        py_why = ("the version this was tested with (GDRNPP's renderer needs it), and torch 2.9 and later\n  "
                  "have no wheels for 3.9")
        fix_line = fix_why = ""
    objs = ", ".join(f"{i} {names[i]}" for i in sorted(names))
    sym = ", ".join(names[i] for i in facts["sym"]) or "none"
    w, h = facts["im_size"]
    sizes = ", ".join(f"`INPUT.{k}={v!r}`" for k, v in input_sizes((w, h)).items())
    cfg_keys = [f"{sizes}: their loaders resize every image to these sizes before cutting crops, and the "
                f"exported `xyz_crop` boxes are in this export's {w}x{h} pixels (with the lmo config's 480/640 an "
                f"image of another size is rescaled: the visible masks come out empty and the coordinate losses 0)",
                f'`DATASETS.TRAIN={_tup(train)}`']
    if trainer == "gdrnet":
        cfg_keys.append("`DATASETS.TRAIN2=()` (the lmo config mixes in a second training set)")
    if first:
        cfg_keys.append(f'`DATASETS.TEST=("{name}_bop_{first}",)` with `MODEL.LOAD_DETS_TEST=True` and '
                        f'`DATASETS.DET_FILES_TEST=("datasets/BOP_DATASETS/{name}/{first}/test_bboxes/oracle_{name}_{first}.json",)` '
                        f"(oracle boxes: the ground truth's visible boxes)")
    cfg_keys.append(f"`{t['heads']}.NUM_CLASSES={len(names)}` (objects {objs}; class index = obj_id - 1), "
                    f"`{t['regions']}={fps_count}` (`fps{fps_count}_and_center` in `models/fps_points.pkl`)")
    if trainer == "gdrnpp":
        cfg_keys.append("`MODEL.POSE_NET.XYZ_ONLINE=False`: the xyz targets are read from `train_pbr/xyz_crop/` "
                        "(their lmo config renders them online instead), and `MODEL.BBOX_TYPE=\"VISIB\"`: on that "
                        "path their loader sets the box mode to x1y1x2y2 and then converts `bbox_obj` (x, y, w, h) "
                        "with it, so their lmo config's `AMODAL_CLIP` crops miss the object (empty visible masks); "
                        "`VISIB` crops the exported `xyz_crop` box, the full silhouette clipped to the image")
    cfg_keys.append(f'`DATASETS.SYM_OBJS` (symmetric: {sym}), `VAL.DATASET_NAME="{name}"` (the CSV is named '
                    f'`*_{name}-{first or "test"}.csv`), `VAL.SPLIT`, `VAL.SPLIT_TYPE`, `VAL.TARGETS_FILENAME`, '
                    f'`VAL.USE_BOP=True` with `VAL.ERROR_TYPES="{EVAL_ERRORS}"` and `VAL.RENDERER_TYPE="python"`: '
                    "after writing the CSV, their BOP toolkit (`lib/pysixd/scripts/eval_pose_results_more.py`) scores "
                    "it; add `vsd` once their renderer is built"
                    + (" (`VAL.SAVE_BOP_CSV_ONLY=True` writes the CSV only)" if trainer == "gdrnpp" else ""))
    cfg_list = "\n".join(f"   - {k}" for k in cfg_keys)
    added = "\n".join(f"   - `{dst}` (the same text as `{src}` here)" for src, dst in new.items())
    guards = "".join(f";\n   - into `{path}`: a check that {why}" for path, _, _, _, why in t["guards"])
    render_cache = ("\nTheir renderer (imported by every run; it renders with `XYZ_ONLINE=True`, `TEST.USE_DEPTH_REFINE` "
                    "or `DEBUG`) caches models by path in `$GDRN/.cache/`:\n`rm -f $GDRN/.cache/models_*.pkl` after a "
                    "re-export." if trainer == "gdrnpp" else "")
    # what each trainer needs compiled before its main_gdrn.py runs at all
    if trainer == "gdrnpp":
        build = f"""

**Build their EGL renderer first**, even though this export needs no rendering (`XYZ_ONLINE=False`):
`{t["scripts"]}/main_gdrn.py` imports `core/gdrn_modeling/engine/engine_utils.py`, whose line 7 imports
`lib.egl_renderer.egl_renderer_v3`, which loads the compiled `lib/egl_renderer/CppEGLRenderer` (and
PyOpenGL and pyassimp): training and testing both fail at that import without it.

    sudo apt-get install -y build-essential cmake libassimp-dev libegl-dev libgl-dev
    cd $GDRN && sh lib/egl_renderer/compile_cpp_egl_renderer.sh
    cd $GDRN && python -c "import lib.egl_renderer.egl_renderer_v3"   # prints nothing (but warnings) once it is built

The build also needs the CUDA toolkit (`nvcc`, in `/usr/local/cuda` or on `PATH`; their CMakeLists has
`find_package(CUDA REQUIRED)`), best the CUDA version of your torch. It runs `cmake` and compiles their bundled
pybind11 2.3.dev1, which fails on Python 3.11 and later (`invalid use of incomplete type 'PyFrameObject'`):
hence Python 3.10. `libassimp-dev` is for pyassimp, which loads `libassimp.so` when the renderer is imported;
`PyOpenGL==3.1.7` because with PyOpenGL 4.0.0 that import fails (`undefined symbol: eglBindAPI`).

Nothing else of theirs needs building for this export: the FPS points (`models/fps_points.pkl`)
and the xyz targets (`train_pbr/xyz_crop/`) come with it."""
    else:
        build = """

Their renderer need not be built for this export: `main_gdrn.py` and what it imports at start
(`engine.py`, `engine_utils.py`) import none, and the FPS points (`models/fps_points.pkl`) and
the xyz targets (`train_pbr/xyz_crop/`) come with it, so their FPS and xyz tools are not needed."""
    split_lines = ", ".join(f"`{s}`" for s in [*train, *(f"{name}_bop_{s}" for s in tests)])
    test_steps = ""
    if first:
        test_steps = f'''
6. Test (the log checked as in step 5):

       cd $GDRN && ./{t["scripts"]}/test_gdrn.sh configs/gdrn/{name}/{name}.py 0 output/gdrn/{name}/{name}/model_final.pth 2>&1 | tee test_{name}.log
       ! grep -q "An error has been caught" test_{name}.log

   It writes the BOP CSV (`find output/gdrn/{name} -name '*_{name}-{first}.csv'`) and logs their toolkit's
   scores of it; datagen's own report of the same CSV:
   `datagen evaluate --dataset $EXPORT --split {first} --results <that CSV>`.'''
        if len(tests) > 1:
            test_steps += f'''
   Other test splits: add `DATASETS.TEST=("{name}_bop_<split>",)`, its `DATASETS.DET_FILES_TEST`,
   `VAL.SPLIT_TYPE` (`marker` for `test_marker`) and `VAL.TARGETS_FILENAME` (`<split>_targets_bop19.json`)
   after `--opts` on the test command, and `--split <split>` to `datagen evaluate`.'''
    return T.fill(T.template("gdrn_training.md"), TITLE=t["title"], NAME=name, REPO=t["repo"], COMMIT=t["commit"],
                REPO_NAME=t["repo"].split("/")[1], REQ_FAILS=t["req_fails"], DEPS=t["deps"], FIX_LINE=fix_line,
                PY_WHY=py_why, FIX_WHY=fix_why, BUILD=build, SCRIPTS=t["scripts"], TRAINER=trainer, ADDED=added,
                FACTORY=t["factory"], PARAMS_FILE=PARAMS_FILE, TEST_UTILS=t["test_utils"], EVAL_SCRIPT=EVAL_SCRIPT,
                GUARDS=guards, SPLITS=split_lines, RENDERER_TOO=", the renderer included" if trainer == "gdrnpp" else "",
                CHECK=check, CONFIG_BASE=t["config_base"].split("/", 1)[1], CONFIG_KEYS=cfg_list, TEST_STEPS=test_steps,
                RENDER_CACHE=render_cache, CHANGED=" ".join(changed), NEW_FILES=" ".join(new.values()))
