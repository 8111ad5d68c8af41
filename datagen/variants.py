"""`datagen variants`: the training datasets of the marker study, each a complete BOP dataset.

    I    no markers            rgb/ <- rgb/,            depth/ <- depth/
    II   fixed markers         rgb/ <- rgb_marker/,     depth/ <- depth_marker/
    III  II inpainted          rgb/ <- rgb_inpaint/,    depth/ <- depth_marker/ (as captured)
    IV   random markers        rgb/ <- rgb_markeraug/,  depth/ <- depth_markeraug/
    V    mix: a fraction `mix` of the scenes from II, the rest from IV (seeded choice)

Folder names are the roman numerals (BOP result names may not contain '_' or '-'). Labels, masks
and gt_info are shared by all variants (the twins have identical labels). A markerless `test/`
split (rendered with `datagen render --split test`) is shared by every variant, with
`test_targets_bop19.json`; `test_marker/` holds the same test views with fixed markers (the paper's
Table 3 check). Files are hardlinked where the filesystem allows, copied otherwise; hardlinked files
are read-only (links.py), and each variant's content record lets `datagen validate` find an edit.

A real capture (`datagen capture`: rgb/ holds the images as taken, with markers) gives II (rgb/ <- rgb/,
depth/ <- depth/) and III (rgb/ <- rgb_inpaint/, depth/ <- depth/), its masks made from the capture's
markers_world.json; I, IV and V need a render's markerless twins and random-marker images.
"""
from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np

from .bop.dataset import BopDataset, open_dataset
from .bop.validate import require_valid
from .bop.writer import targets_file, test_targets, write_models_eval
from .errors import DatagenError
from .fileio import read_json, read_record_json, record_scope, write_json_atomic
from .guard import check_out, clean_stale, options_diff, output_lock, write_content_record
from .links import disk_usage, link_or_copy, link_tree

SOURCES = {"I": ("rgb", "depth"), "II": ("rgb_marker", "depth_marker"), "III": ("rgb_inpaint", "depth_marker"),
           "IV": ("rgb_markeraug", "depth_markeraug")}
DESCRIPTIONS = {"I": "no markers", "II": "fixed markers", "III": "fixed markers removed by inpainting",
                "IV": "random markers (augmentation)", "V": "mix of fixed and random markers"}
SHARED = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_markers.json")
SHARED_DIRS = ("mask", "mask_visib")
VARIANTS = ("I", "II", "III", "IV", "V")
CAPTURE_SOURCES = {"II": ("rgb", "depth"), "III": ("rgb_inpaint", "depth")}
CAPTURE_MARKERS = "markers_world.json"


def is_capture(root: Path) -> bool:
    """A dataset written by `datagen capture` (its record says so)."""
    from .capture import RECORD, STAGE
    try:
        return read_json(Path(root) / RECORD).get("stage") == STAGE
    except (DatagenError, AttributeError):
        return False


def _link_scene(src: Path, dst: Path, rgb: str, depth: str) -> None:
    if not (src / rgb).is_dir():
        raise DatagenError(f"{src / rgb}: missing")
    link_tree(src / rgb, dst / "rgb")
    if (src / depth).is_dir():
        link_tree(src / depth, dst / "depth")
    for d in SHARED_DIRS:
        link_tree(src / d, dst / d)
    for f in SHARED:
        if (src / f).is_file():
            link_or_copy(src / f, dst / f)


def mix_choice(scene_ids: list[int], mix: float, seed: int) -> set[int]:
    """The scenes V takes from II (the others come from IV): a seeded, order-independent choice."""
    rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(5,)))
    order = rng.permutation(len(scene_ids))
    k = int(round(mix * len(scene_ids)))
    return {scene_ids[i] for i in order[:k]}


def _sources(v: str, sd: Path, from_ii: set[int], capture: bool = False) -> tuple[str, str]:
    """The rgb and depth folders a variant takes from a scene (V: II's or IV's, by the seeded choice)."""
    if capture:
        return CAPTURE_SOURCES[v]
    return SOURCES["II" if int(sd.name) in from_ii else "IV"] if v == "V" else SOURCES[v]


def _variant_inputs(src: BopDataset, train: list[Path], tests: list[Path], v: str, from_ii: set[int],
                    capture: bool = False) -> str:
    """Identity of every source file a variant links (name, size, mtime), checked on each rerun."""
    paths = []
    for sd in train:
        rgb, depth = _sources(v, sd, from_ii, capture)
        paths += [sd / rgb, sd / depth, *(sd / d for d in SHARED_DIRS), *(sd / f for f in SHARED)]
    for sd in tests:
        paths += [sd / "rgb", sd / "depth", sd / "rgb_marker", sd / "depth_marker",
                  *(sd / d for d in SHARED_DIRS), *(sd / f for f in SHARED)]
    return src.fingerprint(*paths)


def _iii_mask_options(render_dir: Path, capture: bool = False) -> dict:
    """The masks III is made from: those masks.json records as complete for the fixed markers (made
    earlier from scene_markers.json, or a capture's markers_world.json, they keep their settings), else
    the masks stage's defaults."""
    from .markers.stage import mask_options
    markers = (render_dir / CAPTURE_MARKERS).resolve() if capture else None
    mpath = render_dir / "masks.json"
    prev = (read_record_json(mpath).get("train_pbr/marker") if mpath.is_file() else None) or {}
    o = prev.get("options") if prev.get("complete") else None
    if o and o["markers_source"] == (str(markers) if capture else "scene_markers.json"):
        return o
    return mask_options("marker", "train_pbr", (4, 8), markers_file=markers)


def _iii_options(src: BopDataset, backend: str, mode: str, masks: dict) -> dict:
    """The options III's inpainting runs with, known before anything is made, so a variant III built
    otherwise is refused before the render is touched (`masks`: `_iii_mask_options`)."""
    from .inpaint.driver import REMOVER_MODE, inpaint_options
    remover = None
    if backend == "learned":  # variants take the shipped remover, as inpaint does without --remover
        from .inpaint.learned import DEFAULT_MODEL
        remover, mode = DEFAULT_MODEL, REMOVER_MODE
    return inpaint_options(src, "train_pbr", "marker", backend, mode, None, remover, mask_options=masks)


def _check_iii_folders(src: BopDataset, masks: dict) -> None:
    """The mask and inpainted folders III makes in the render may be made there (checked before any is)."""
    from .inpaint.driver import check_inpaint_folders
    from .markers.stage import check_mask_folders
    check_mask_folders(src, "train_pbr", "marker", masks["dilations"])
    check_inpaint_folders(src, "train_pbr", "rgb_inpaint")


def _inpaint_for_iii(src: BopDataset, backend: str, mode: str, progress: bool, masks: dict,
                     capture: bool = False) -> dict:
    """Masks and inpainting for III, each resumed or redone scene by scene as their records say, so III
    is never built from a mix of old and new images. Masks made earlier keep their settings (`masks`:
    `_iii_mask_options`); a capture's come from its markers_world.json."""
    from .inpaint.driver import inpaint_dataset
    from .markers.stage import make_masks
    o = masks
    markers = (src.root / CAPTURE_MARKERS).resolve() if capture else None
    make_masks(src, "train_pbr", "marker", o["dilations"], o["element"], markers, o["depth_tol_rel"],
               progress=progress, depth=o.get("depth", "exact"))
    return inpaint_dataset(src, "train_pbr", "marker", backend, "rgb_inpaint", mode, progress=progress)


@record_scope()
def build_variants(render_dir: str | Path | BopDataset, out: str | Path, mix: float = 0.5,
                   inpaint_backend: str | None = None, inpaint_mode: str | None = None, seed: int = 0,
                   variants=None, progress: bool = True) -> dict:
    """Build (or reuse) each variant (default: all a render or a capture gives). A variant already in OUT
    is reused only when it was built with the same options from unchanged inputs; otherwise the command
    stops and says how to rebuild it. The walk: open the source (one BopDataset handle, `render_dir` or
    opened on it), check it (`check_source`), plan every variant, then write; masks, inpainting and the
    variant writers take the same handle, so each split is listed and each label file read once."""
    src = open_dataset(render_dir)
    render_dir = src.root
    if not 0.0 <= mix <= 1.0:
        raise DatagenError(f"--mix must be in [0, 1], got {mix}")
    out = check_out(out, "--out", inputs=(render_dir,))
    backend, mode, note = iii_backend(render_dir, out, inpaint_backend, inpaint_mode)
    capture = is_capture(render_dir)
    variants = tuple(variants or (CAPTURE_SOURCES if capture else VARIANTS))
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise DatagenError(f"unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    other = sorted(set(variants) - set(CAPTURE_SOURCES)) if capture else []
    if other:
        raise DatagenError(f"{render_dir}: a capture (capture.json) holds the images as taken: it gives variants "
                           f"{list(CAPTURE_SOURCES)} (as captured, inpainted); {other} need a render's markerless "
                           f"twins and random-marker images: pass --variants II,III")
    train, tests = check_source(src, capture)
    with output_lock(out):
        summary = _build_locked(src, out, mix, backend, mode, seed, variants, progress, train, tests, capture)
    return dict(summary, note=note) if note and "III" in variants else summary


def check_source(src: BopDataset, capture: bool = False) -> tuple[list[Path], list[Path]]:
    """The scenes of the render's train_pbr and (when it has one) test split, every folder the variants
    link from checked and the splits validated, before anything is written. The handle keeps the
    listings and the label files validation reads, for the stages after."""
    train = src.scenes("train_pbr")
    if not train:
        raise DatagenError(f"{src.root / 'train_pbr'}: no scenes; render with `datagen render` first")
    src.require_folders("train_pbr", ("rgb",) if capture else ("rgb", "rgb_marker", "rgb_markeraug"),
                        "variants need a datagen render with marker twins (rgb/, rgb_marker/, rgb_markeraug/) or a "
                        "`datagen capture` (rgb/)")
    tests = src.require_folders("test", ("rgb", "rgb_marker"),
                                "the test split gives every variant test/ (from rgb/) and test_marker/ (from "
                                "rgb_marker/): render it with `datagen render --split test`"
                                ) if src.has_split("test") else []
    splits = ["train_pbr"] + (["test"] if src.has_split("test") else [])
    require_valid(src.root, splits, why="; variants are built from it", dataset=src)
    return train, tests


def iii_backend(render_dir: Path, out: Path, backend: str | None, mode: str | None) -> tuple[str, str, str | None]:
    """III's inpainting backend and mode, and a note. With none given, a III already in OUT, or else the
    render's rgb_inpaint/, made with another backend (fsr, the default before the learned remover) keeps
    it: a rerun without options reuses what it made instead of refusing it (driver.resolve_backend)."""
    from .inpaint.driver import classical_backend, recorded_backend, resolve_backend
    m = out / "III" / "manifest.json"
    prev = classical_backend((read_json(m).get("options") or {}).get("inpaint")) if m.is_file() else None
    if prev:
        return resolve_backend(prev, backend, mode, str(out / "III"))
    return resolve_backend(recorded_backend(render_dir, "train_pbr", "rgb_inpaint"), backend, mode,
                           f"{render_dir / 'train_pbr'}/*/rgb_inpaint/")


def _build_locked(src, out, mix, backend, mode, seed, variants, progress, train, tests, capture) -> dict:
    render_dir = src.root
    clean_stale(out, (".*.tmp", *(f".{v}.tmp_*" for v in VARIANTS)))
    recipe = render_dir / "recipe.yaml"
    recipe_hash = hashlib.sha256(recipe.read_bytes()).hexdigest()[:16] if recipe.is_file() else None
    # the masks III is made from, read once: masks.json does not change before make_masks runs
    iii_masks = _iii_mask_options(render_dir, capture) if "III" in variants else None
    iii = _iii_options(src, backend, mode, iii_masks) if "III" in variants else None
    targets = test_targets(render_dir / "test", dataset=src) if tests else None
    ids = [int(sd.name) for sd in train]
    from_ii = mix_choice(ids, mix, seed)
    summary = {"variants": {}}
    plan = {}
    for v in variants:  # every existing variant is checked before anything is made, in OUT or in the render
        dst = out / v
        options = {"variant": v, "source": str(render_dir.resolve()), "recipe_hash": recipe_hash,
                   "mix": mix if v == "V" else None, "seed": seed if v == "V" else None,
                   "inpaint": iii if v == "III" else None}
        if dst.exists():
            inputs = _variant_inputs(src, train, tests, v, from_ii, capture)
            m = read_json(dst / "manifest.json") if (dst / "manifest.json").is_file() else {}
            if m.get("options") == options and m.get("inputs") == inputs:
                summary["variants"][v] = m
                continue
            why = (f"options differ ({options_diff(m['options'], options)})" if m.get("options") not in (None, options)
                   else "its source files changed since" if m.get("options") else "it has no manifest of this datagen")
            raise DatagenError(f"{dst}: holds variant {v} built otherwise: {why}; delete {dst} to rebuild it, "
                               f"or choose a new --out")
        plan[v] = options
    inpaint_rec = None
    if "III" in plan:
        _check_iii_folders(src, iii_masks)
        inpaint_rec = _inpaint_for_iii(src, backend, mode, progress, iii_masks, capture)
        if inpaint_rec["options"] != iii:
            raise RuntimeError(f"III: inpainted with {inpaint_rec['options']}, planned {iii}")
    plan = {v: (options, _variant_inputs(src, train, tests, v, from_ii, capture)) for v, options in plan.items()}
    for v, (options, inputs) in plan.items():
        dst = out / v
        tmp = out / f".{v}.tmp_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            for f in ("camera.json",):
                link_or_copy(render_dir / f, tmp / f)
            link_tree(render_dir / "models", tmp / "models")
            if (render_dir / "models_eval").is_dir():  # renders made before datagen wrote it get it linked here
                link_tree(render_dir / "models_eval", tmp / "models_eval")
            else:
                write_models_eval(tmp / "models")
            images = instances = 0
            for sd in train:
                rgb, depth = _sources(v, sd, from_ii, capture)
                _link_scene(sd, tmp / "train_pbr" / sd.name, rgb, depth)
                gt = src.gt(sd)
                images += len(gt)
                instances += sum(len(x) for x in gt.values())
            for sd in tests:
                _link_scene(sd, tmp / "test" / sd.name, "rgb", "depth")
                _link_scene(sd, tmp / "test_marker" / sd.name, "rgb_marker", "depth_marker")
            if targets is not None:
                for split in ("test", "test_marker"):
                    write_json_atomic(targets_file(tmp, split), targets, indent=None)
            manifest = {"variant": v, "description": DESCRIPTIONS[v], "source": str(render_dir.resolve()),
                        "recipe_hash": recipe_hash, "seed": seed, "options": options, "inputs": inputs,
                        "counts": {"scenes": len(train), "images": images, "instances": instances,
                                   "test_scenes": len(tests)}}
            if v == "V":
                manifest["mix"] = {"fraction_from_II": mix, "scenes_from_II": sorted(from_ii),
                                   "scenes_from_IV": sorted(set(ids) - from_ii)}
            if v == "III":
                manifest["inpaint"] = inpaint_rec
            write_json_atomic(tmp / "manifest.json", manifest)
            write_content_record(tmp, "variants")
            os.rename(tmp, dst)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        summary["variants"][v] = manifest
    summary["variants"] = {v: summary["variants"][v] for v in variants}
    usage = disk_usage(*[out / v for v in variants], besides=render_dir)
    one = disk_usage(out / variants[0])["apparent"] if variants else 0
    summary["disk"] = {"all_variants_as_copies": usage["apparent"], "one_variant_copy": one,
                       "all_variants_new_bytes": usage["actual"]}
    return summary
