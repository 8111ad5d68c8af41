"""The output root and its records: the recipe and camera a folder was rendered with, how an older
recipe reads today (`_migrate`, `as_made`), and which scene folders are complete."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import yaml

from ..bop.writer import camera_json, write_models
from ..errors import DatagenError
from ..fileio import check_writable_dir, dumps_json, read_json, write_bytes_atomic, write_json_atomic
from ..geometry import Intrinsics
from ..objects import ObjectLibrary
from ..recipe import Recipe


log = logging.getLogger("datagen.render")


def scene_complete(folder: Path) -> bool:
    """A scene folder is complete when its timings, written last inside the temporary folder, are there."""
    return (folder / "scene_timings.json").is_file()


def _recipe_file(out: Path, split: str) -> Path:
    return out / ("recipe.yaml" if split == "train_pbr" else f"recipe_{split}.yaml")


def prepare_root(out: Path, recipe: Recipe, split: str, intr: Intrinsics, library: ObjectLibrary,
                 target_ids: list[int]) -> None:
    """Write (or check) the dataset-level files; refuse to mix recipes in one folder."""
    check_writable_dir(out)
    rfile = _recipe_file(out, split)
    body = recipe.model_dump(mode="json")
    body_cmp = {k: v for k, v in body.items() if k != "scenes"}  # more scenes may be added later
    body_cmp["render"] = {k: v for k, v in body_cmp["render"].items() if k != "device"}  # a run option
    # files left by a run that failed before its first scene bind nothing: the corrected command may replace them
    split_done = any(scene_complete(sd) for sd in (out / split).glob("*"))
    any_done = split_done or any(scene_complete(sd) for sd in out.glob("*/*"))
    keep = False  # an equivalent recipe file is left as written: what was built from it stays valid
    if rfile.is_file() and split_done:
        old = yaml.safe_load(rfile.read_text()) or {}
        old = _migrate(old)
        try:  # fields added to the recipe since that render read as their defaults
            old = type(recipe).model_validate(old).model_dump(mode="json")
        except Exception:
            pass  # compared as written: any difference is reported below
        old.get("render", {}).pop("device", None)
        keep = old == {**body, "render": body_cmp["render"]}
        old.pop("scenes", None)
        if old != body_cmp:
            diff = _differing(old, body_cmp)
            raise DatagenError(f"{rfile}: {out} was rendered from a different recipe (fields differing: "
                               f"{', '.join(diff)}); use a new --out, or the same recipe and options to resume")
    cam = camera_json(intr, recipe.output.depth_scale)
    cfile = out / "camera.json"
    if any_done and cfile.is_file() and read_json(cfile) != json_roundtrip(cam):
        raise DatagenError(f"{cfile}: the folder holds another camera ({read_json(cfile)}); use a new --out")
    if not keep:
        write_bytes_atomic(rfile, yaml.safe_dump(body, sort_keys=False).encode())
    write_json_atomic(cfile, cam)
    write_models(library, target_ids, out / "models")


def _differing(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields that differ between two recipe bodies."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differing(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}")
    return out


def _migrate(old: dict) -> dict:
    """A recipe written by an older version, as this version reads it: renders from before
    `render.twins` rendered every twin in full (or in a box, `twin_margin_px`, which stays a difference),
    before `markers.indirect` every ray saw the markers, before `markers.bounce_shadows` markers seen by
    shadow rays shadowed every vertex's, before `render.denoise_prefilter` a denoiser's guides were
    prefiltered accurately (without a denoiser the field changes nothing), before `room.style` rooms
    were randomised, and before `cameras.min_clearance_mm` a camera could stand against an object, and before
    `sensor.rgb.auto_exposure` the realistic camera model metered nothing."""
    room = old.get("room")
    if isinstance(room, dict) and "style" not in room:  # before room.style every room was randomised
        old = {**old, "room": {**room, "style": "randomised"}}
    m = old.get("markers")
    if isinstance(m, dict) and "indirect" not in m:  # markers were seen by every ray
        m = {**m, "indirect": True}
        old = {**old, "markers": m}
    if isinstance(m, dict) and "bounce_shadows" not in m:  # shadow rays of every vertex saw them
        old = {**old, "markers": {**m, "bounce_shadows": not m.get("indirect", False)}}
    rgb = (old.get("sensor") or {}).get("rgb")
    if isinstance(rgb, dict) and rgb.get("model") == "realistic" and "auto_exposure" not in rgb:
        old = {**old, "sensor": {**old["sensor"], "rgb": {**rgb, "auto_exposure": False}}}  # no metering then
    c = old.get("cameras")
    if isinstance(c, dict) and "min_clearance_mm" not in c:  # cameras kept no distance from the objects
        old = {**old, "cameras": {**c, "min_clearance_mm": 0.0}}
    r = old.get("render")
    if isinstance(r, dict) and "denoise_prefilter" not in r:  # denoised guides were prefiltered accurately
        r = {**r, "denoise_prefilter": "accurate" if r.get("denoiser", "none") != "none" else "fast"}
        old = {**old, "render": r}
    if isinstance(r, dict) and "twins" not in r:
        r = dict(r)
        if r.get("twin_margin_px") is None:
            r.pop("twin_margin_px", None)
            r["twins"] = "full"
        old = {**old, "render": r}
    return old


def as_made(recipe: Recipe, out: Path, split: str) -> Recipe:
    """The recipe a resumed render goes on with: one made before `sensor.rgb.auto_exposure` existed
    metered nothing, and resumes so (as docs/render.md says) when the recipe given leaves the field unset."""
    rgb = recipe.sensor.rgb
    rfile = _recipe_file(out, split)
    if rgb.model != "realistic" or "auto_exposure" in rgb.model_fields_set or not rfile.is_file():
        return recipe
    if not any(scene_complete(sd) for sd in (out / split).glob("*")):
        return recipe
    try:
        old = yaml.safe_load(rfile.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return recipe  # prepare_root reports the file
    old_rgb = (old.get("sensor") or {}).get("rgb") if isinstance(old, dict) else None
    if not (isinstance(old_rgb, dict) and old_rgb.get("model") == "realistic" and "auto_exposure" not in old_rgb):
        return recipe
    log.info("%s: rendered before sensor.rgb.auto_exposure existed; resuming as it was made (auto_exposure: "
             "false, no metering)", rfile)
    return recipe.model_copy(update={"sensor": recipe.sensor.model_copy(
        update={"rgb": rgb.model_copy(update={"auto_exposure": False})})})


def json_roundtrip(obj):
    return json.loads(dumps_json(obj))
