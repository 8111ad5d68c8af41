"""Rendering a dataset: scenes in order, each written to a temporary folder and renamed when whole.

A scene folder that exists is complete; re-running the same command skips it. Seeds come from
(recipe seed, split, scene id) only, so an interrupted and resumed run equals an uninterrupted one.

In the order data flows: `camera` (the intrinsics), `root` (the output root's recipe, camera and
complete scenes), `scene_render` (one scene's views with Blender), `executors` (this process, a local
pool or Ray), and here `render_dataset`, which checks the recipe and runs them under the folder's lock.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

from pydantic import ValidationError

from ..bop.writer import targets_file, test_targets
from ..contact import contact_sheet
from ..errors import DatagenError
from ..fileio import write_json_atomic
from ..geometry import Intrinsics
from ..guard import check_out, clean_stale, output_lock
from ..objects import ObjectLibrary
from ..recipe import Recipe, format_errors, load_recipe
from ..scene import SPLITS
from .camera import resolve_intrinsics
from .executors import dispatch
from .root import as_made, prepare_root, scene_complete

log = logging.getLogger("datagen.render")


RENDER_FLAGS = {"scenes": "--scenes", "cameras.views_per_scene": "--views", "render.seed": "--seed",
                "render.samples": "--samples", "render.device": "--device", "render.twins": "--twins",
                "objects.bop_dataset": "--bop-dataset", "render.denoiser": "--denoiser"}


def render_dataset(recipe_path: str | Path, out: str | Path, *, split: str = "train_pbr", scenes: int | None = None,
                   views: int | None = None, seed: int | None = None, resolution: tuple[int, int] | None = None,
                   samples: int | None = None, threads: int = 0, progress: bool = True, sheet: bool = True,
                   workers: int = 1, max_scenes_per_worker: int | None = None, executor: str = "local",
                   address: str | None = None, shard: tuple[int, int] | None = None,
                   overrides: dict | None = None, device: str | None = None,
                   gpus: list[int] | None = None, twins: str | None = None,
                   bop_dataset: str | Path | None = None, denoiser: str | None = None) -> dict:
    """Render (or resume) a dataset; returns a summary with per-stage seconds per view. `bop_dataset`: a
    BOP dataset whose objects (all of them targets, none of the recipe's) and camera replace the recipe's.

    Scenes are independent (seeded by recipe seed, split and scene id), so one worker, K workers,
    a Ray cluster or N shards of a job array all produce the same dataset.
    """
    if split not in SPLITS:
        raise DatagenError(f"unknown split '{split}'; choose from {list(SPLITS)}")
    if workers < 1:
        raise DatagenError(f"--workers must be >= 1, got {workers}")
    if executor not in ("local", "ray"):
        raise DatagenError(f"--executor must be local or ray, got '{executor}'")
    if shard is not None and not (0 <= shard[0] < shard[1]):
        raise DatagenError(f"--shard I/N needs 0 <= I < N, got {shard[0]}/{shard[1]}")
    if threads < 0:
        raise DatagenError(f"--threads must be >= 0 (0: all cores), got {threads}")
    if max_scenes_per_worker is not None and max_scenes_per_worker < 1:
        raise DatagenError(f"--max-scenes-per-worker must be >= 1, got {max_scenes_per_worker}")
    out = check_out(out, "--out")
    overrides = dict(overrides or {})
    if scenes is not None:
        overrides["scenes"] = scenes
    if views is not None:
        overrides["cameras.views_per_scene"] = views
    if seed is not None:
        overrides["render.seed"] = seed
    if samples is not None:
        overrides["render.samples"] = samples
    if device is not None:
        overrides["render.device"] = device
    if twins is not None:
        overrides["render.twins"] = twins
    if denoiser is not None:
        overrides["render.denoiser"] = denoiser
    if bop_dataset is not None:  # its objects and camera, not the recipe's (library distractors name the recipe's library)
        overrides.update({"objects.bop_dataset": str(Path(bop_dataset).resolve()), "objects.models_dir": None,
                          "objects.targets": [], "objects.distractors.library": [], "render.intrinsics": None,
                          "render.camera_json": None})
    recipe = as_made(load_recipe(recipe_path, overrides, RENDER_FLAGS), out, split)
    M = recipe.markers  # what reaches beyond the influence region, if markers are seen by more rays
    leak = (("markers.indirect", "the markers' bounced light and reflections reach") if M.indirect else
            ("markers.bounce_shadows", "light bounced off the markers' shadows reaches") if M.bounce_shadows else None)
    if leak and recipe.render.twins == "influence":
        log.warning("%s: true with render.twins: influence: %s beyond their influence region, so these twins "
                    "differ from full twins at single pixels (docs/render.md, twins); use --twins full for exact "
                    "twins", *leak)
    intr = resolve_intrinsics(recipe, resolution)
    if resolution is not None:  # validated like the recipe itself, before anything is written
        body = recipe.model_dump(mode="json")
        body["render"]["resolution"] = list(resolution)
        try:
            recipe = Recipe.model_validate(body)
        except ValidationError as e:
            raise DatagenError(format_errors(f"{recipe_path} with --resolution", e)) from None
    library = ObjectLibrary(recipe.objects.models_dir)
    target_ids = [library.resolve(t.object) for t in recipe.objects.targets]
    for oid in target_ids + [library.resolve(x) for x in recipe.objects.distractors.library]:
        library.get(oid).mesh  # fail early on a missing or broken model file
    _check_distractor_models(recipe, recipe_path)
    _check_rest_prior(recipe, recipe_path, target_ids)
    _check_appearance(recipe)
    _check_stereo(recipe, intr)
    from .devices import choose  # bpy: the device is checked before anything is written
    dev = choose(recipe.render.device, gpus)
    if recipe.render.denoiser == "optix" and dev.type != "OPTIX":
        raise DatagenError(f"{recipe_path}: render.denoiser: optix needs an OptiX device, and this run renders on "
                           f"{dev.type} ({', '.join(dev.names) or 'CPU'}); use render.denoiser: oidn (any device) "
                           f"or none, or --device optix where there is one")
    with output_lock(out):  # one writer per dataset; workers and Ray tasks run under this lock
        return _render_locked(recipe, out, split, intr, library, target_ids, shard, threads, progress, sheet,
                              workers, max_scenes_per_worker, executor, address, dev, gpus)


def _check_rest_prior(recipe: Recipe, recipe_path, target_ids: list[int]) -> None:
    """physics.rest_prior reads and names every target, before anything is written."""
    from ..rest import read_rest_prior
    P = recipe.physics
    if P.rest_prior is None:
        return
    if not P.rest_prior.is_file():
        raise DatagenError(f"{recipe_path}: physics.rest_prior {P.rest_prior}: file not found (`datagen real-test` "
                           f"writes OUT/rest_prior.json)")
    missing = sorted(set(target_ids) - set(read_rest_prior(str(P.rest_prior))))
    if missing:
        raise DatagenError(f"{P.rest_prior}: has no rest for the targets {missing}; a prior from a real split "
                           f"holds the objects annotated in it: render those, or drop these from objects.targets")


def _check_distractor_models(recipe: Recipe, recipe_path) -> None:
    """Every model of objects.distractors.models_dir reads, before anything is written."""
    from ..scene import distractor_library
    where = recipe.objects.distractors.models_dir
    if where is None:
        return
    fix = ("objects.distractors.models_dir must be a BOP models folder (obj_XXXXXX.ply + models_info.json), "
           "e.g. another BOP dataset's models/")
    if not where.is_dir():
        raise DatagenError(f"{recipe_path}: objects.distractors.models_dir {where}: folder not found; {fix}")
    if not (where / "models_info.json").is_file():
        raise DatagenError(f"{where / 'models_info.json'}: not found; {fix}")
    lib = distractor_library(str(where))
    if not lib.info:
        raise DatagenError(f"{where / 'models_info.json'}: lists no objects; {fix}")
    for oid in sorted(lib.info):
        lib.get(oid).mesh


def _check_stereo(recipe: Recipe, intr: Intrinsics) -> None:
    """A stereo sensor whose disparity search cannot reach the near end of its range would give wrong
    depths (false matches), not holes, for nearer surfaces: refuse it before rendering."""
    from ..sensors import stereo_disparities
    S = recipe.sensor
    if S.depth != "stereo":
        return
    need = intr.fx * S.stereo_baseline_mm / S.range_mm[0]
    n = stereo_disparities(intr.fx, S.stereo_baseline_mm, S.range_mm[0], intr.width)
    if need > n:
        raise DatagenError(
            f"sensor.depth stereo: a surface at sensor.range_mm's near end ({S.range_mm[0]:g} mm) has a disparity "
            f"of {need:.0f} px, beyond the {n} px the matcher can search at {intr.width} px wide (at most half the "
            f"width); raise sensor.range_mm's near end to {intr.fx * S.stereo_baseline_mm / n:.0f} mm or more, "
            f"shorten sensor.stereo_baseline_mm, or render wider")


def _check_appearance(recipe: Recipe) -> None:
    """Every texture map and HDRI the recipe may draw, decoded once before anything is written: a bad
    one fails here naming its file, not in the middle of a render."""
    from .. import appearance
    appearance.room_textures(recipe.room.texture_dir)
    L = recipe.lights
    if L.hdri_prob is None and recipe.room.style == "realistic" or (L.hdri_prob or 0) > 0:
        for f in appearance.hdri_files(L.hdri_dir):
            appearance.hdri_stats(f)


def _render_locked(recipe, out, split, intr, library, target_ids, shard, threads, progress, sheet, workers,
                   max_scenes_per_worker, executor, address, dev, gpus) -> dict:
    prepare_root(out, recipe, split, intr, library, target_ids)
    split_dir = out / split
    split_dir.mkdir(parents=True, exist_ok=True)
    clean_stale(out, (".*.tmp", "models/.*.tmp", "models_eval/.*.tmp", f"{split}/.tmp_*", f"{split}/.*.old_*"))
    # a range and a generator, not lists: memory stays flat however many scenes the recipe asks for
    mine = range(recipe.scenes) if shard is None else range(shard[0], recipe.scenes, shard[1])
    finished = {int(d.name) for d in os.scandir(split_dir) if d.name.isdigit() and d.is_dir()}  # one listing,
    finished = {s for s in finished if s in mine and scene_complete(split_dir / f"{s:06d}")}  # not a stat per id
    rj = recipe.model_dump_json()
    base = {"key": recipe.hash() + str(intr), "recipe": rj, "intr": [intr.fx, intr.fy, intr.cx, intr.cy, intr.width,
                                                                      intr.height],
            "threads": threads, "split": split, "seed": recipe.render.seed, "split_dir": str(split_dir),
            "device": dev.type.lower(), "gpus": gpus}
    jobs = (dict(base, scene_id=s) for s in mine if s not in finished)
    from tqdm import tqdm
    bar = tqdm(total=len(mine), initial=len(finished), desc=f"render {split}", unit="scene",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    done: list[dict] = []

    def on_done(res):
        done.append(res)
        bar.update(1)

    try:
        try:
            dispatch(jobs, executor, workers, max_scenes_per_worker, address, on_done)
        except OSError as e:  # a full disk, a file made unwritable under us
            raise DatagenError(f"{e.filename or out}: {e.strerror} while rendering; the {len(done)} scene(s) "
                               f"finished in this run and all earlier ones are complete and intact; fix it "
                               f"(free space, permissions) and rerun the same command to resume") from None
    finally:
        bar.close()
    complete = all(scene_complete(split_dir / f"{s:06d}") for s in range(recipe.scenes))
    if split.startswith("test") and complete:
        write_json_atomic(targets_file(out, split), test_targets(split_dir), indent=None)
    summary = {"out": str(out), "split": split, "scenes": recipe.scenes, "rendered": len(done), "device": dev.record(),
               "workers": {str(r["pid"]): sum(1 for x in done if x["pid"] == r["pid"]) for r in done}}
    timings = [r["timings"] for r in sorted(done, key=lambda r: r["scene_id"])]
    if timings:
        n_views = sum(t["views"] for t in timings)
        keys = [k for k in timings[0] if k not in ("views", "device")]
        summary["seconds_per_view"] = {k: sum(t[k] for t in timings) / n_views for k in keys}
        summary["seconds_per_view"]["total"] = sum(summary["seconds_per_view"].values())
    summary["rss_mb_per_scene"] = [r.get("rss_mb") for r in sorted(done, key=lambda r: r["scene_id"])]
    if sheet and complete:
        p = contact_sheet(split_dir, out / f"contact_sheet_{split}.png")
        summary["contact_sheet"] = str(p) if p else None
    return summary
