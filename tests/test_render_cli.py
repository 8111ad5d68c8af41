"""Resuming, seeding and bad input for `datagen render` (real Blender runs)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, TINY, TINY_ARGS, datagen, small_disk
from helpers import labels

pytestmark = pytest.mark.slow


def test_different_seed_gives_different_labels(tiny_dataset, tmp_path):
    out = tmp_path / "seed8"
    datagen("render", TINY, "--out", out, *TINY_ARGS, "--seed", "8", "--scenes", "1")
    a = labels(tiny_dataset)["000000/scene_gt.json"]
    b = labels(out)["000000/scene_gt.json"]
    assert a != b


def test_sigkill_mid_scene_then_resume_equals_uninterrupted(tiny_dataset, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "datagen.cli", "render", str(TINY), "--out", str(out), *TINY_ARGS]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 300
    killed_mid_scene = False
    try:
        while time.time() < deadline and proc.poll() is None:
            tmp = list((out / "train_pbr").glob(".tmp_000001_*/rgb/000000.png")) if (out / "train_pbr").exists() else []
            if tmp:
                os.killpg(proc.pid, signal.SIGKILL)
                killed_mid_scene = True
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert killed_mid_scene, "the run finished before it could be killed mid-scene"
    # the half scene does not look done
    assert not (out / "train_pbr" / "000001").exists()
    assert (out / "train_pbr" / "000000").is_dir()
    datagen("render", TINY, "--out", out, *TINY_ARGS)
    assert not list((out / "train_pbr").glob(".tmp_*"))
    assert labels(out) == labels(tiny_dataset)


def _recipe_variant(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load(TINY.read_text())
    edit(data)
    p = tmp_path / "recipe.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _assert_fails(p: subprocess.CompletedProcess, *needles, out: Path | None = None):
    assert p.returncode != 0
    for n in needles:
        assert n in p.stderr, f"{n!r} not in: {p.stderr}"
    assert "Traceback" not in p.stderr
    if out is not None and (out / "train_pbr").exists():
        assert not [d for d in (out / "train_pbr").iterdir() if d.name.isdigit()], "a scene was marked complete"


def test_unknown_recipe_field(tmp_path):
    r = _recipe_variant(tmp_path, lambda d: d["cameras"].update({"distnce_mm": [1, 2]}))
    _assert_fails(datagen("render", r, "--out", tmp_path / "o", check=False), str(r), "cameras.distnce_mm",
                  "unknown field", out=tmp_path / "o")


def test_negative_marker_radius(tmp_path):
    r = _recipe_variant(tmp_path, lambda d: d.setdefault("markers", {}).update({"radius_mm": -3}))
    _assert_fails(datagen("render", r, "--out", tmp_path / "o", check=False), str(r), "markers.radius_mm", "-3",
                  out=tmp_path / "o")


def test_missing_object_file(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    src = ROOT / "objects" / "models"
    for f in ("models_info.json", "names.json", "markers.json", "obj_000002.ply"):
        (models / f).write_bytes((src / f).read_bytes())
    r = _recipe_variant(tmp_path, lambda d: d["objects"].update({"models_dir": str(models)}))
    _assert_fails(datagen("render", r, "--out", tmp_path / "o", check=False), "obj_000001.ply", "not found",
                  out=tmp_path / "o")


def test_camera_constraints_never_met(tmp_path):
    def edit(d):
        d["cameras"].update({"elevation_deg": [-80, -70], "max_tries": 3})  # always under the floor
        d["scenes"] = 1
    r = _recipe_variant(tmp_path, edit)
    out = tmp_path / "o"
    p = datagen("render", r, "--out", out, *TINY_ARGS, check=False)
    _assert_fails(p, "cameras.max_tries=3", "cameras.elevation_deg=[-80.0, -70.0]", out=out)
    assert not list((out / "train_pbr").glob(".tmp_*"))


def test_unwritable_output_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    _assert_fails(datagen("render", TINY, "--out", blocker / "ds", check=False), str(blocker / "ds"),
                  "not writable")


def test_rendering_into_a_folder_of_another_recipe_is_refused(tiny_dataset, tmp_path):
    r = _recipe_variant(tmp_path, lambda d: d["render"].update({"samples": 5}))
    p = datagen("render", r, "--out", tiny_dataset, *TINY_ARGS, check=False)
    _assert_fails(p, "recipe.yaml", "different recipe", "render.samples")


def test_a_render_from_before_twins_resumes_as_full_twins_only(tiny_dataset, tmp_path):
    """A dataset whose recipe.yaml predates `render.twins` and `markers.indirect` rendered full twins of
    markers every ray saw: resuming it with today's defaults is refused by name; with those settings
    it is accepted, and its recipe.yaml stays as written (variants built from it record its hash)."""
    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    body = yaml.safe_load((old / "recipe.yaml").read_text())
    body["render"].pop("twins")
    body["render"]["twin_margin_px"] = None
    body["markers"].pop("indirect")
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))
    written = (old / "recipe.yaml").read_bytes()
    _assert_fails(datagen("render", TINY, "--out", old, *TINY_ARGS, check=False), "render.twins", "markers.indirect")
    r = _recipe_variant(tmp_path, lambda d: d.setdefault("markers", {}).update({"indirect": True}))
    datagen("render", r, "--out", old, *TINY_ARGS, "--twins", "full")
    assert (old / "recipe.yaml").read_bytes() == written


def test_a_render_from_before_camera_only_shadows_resumes_with_bounce_shadows_only(tiny_dataset, tmp_path):
    """A dataset whose recipe.yaml predates `markers.bounce_shadows` rendered markers that shadowed every
    path vertex: resuming it with today's defaults is refused by that name, and with the field set it
    is accepted with a warning (influence twins miss the bounced paths), its recipe.yaml left as written."""
    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    body = yaml.safe_load((old / "recipe.yaml").read_text())
    assert body["markers"].pop("bounce_shadows") is False  # today's default, written out
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))
    written = (old / "recipe.yaml").read_bytes()
    _assert_fails(datagen("render", TINY, "--out", old, *TINY_ARGS, check=False), "markers.bounce_shadows")
    r = _recipe_variant(tmp_path, lambda d: d.setdefault("markers", {}).update({"bounce_shadows": True}))
    p = datagen("render", r, "--out", old, *TINY_ARGS)
    assert "markers.bounce_shadows: true with render.twins: influence" in p.stderr  # its regions miss some paths
    assert (old / "recipe.yaml").read_bytes() == written


def test_a_render_from_before_denoise_prefilter_resumes_as_it_was_made(tiny_dataset, tmp_path):
    """A recipe.yaml that predates `render.denoise_prefilter`: without a denoiser the field changes nothing,
    so the render resumes under today's defaults; with oidn its guides were prefiltered accurately, so
    resuming with today's fast prefilter is refused by the field's name."""
    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    body = yaml.safe_load((old / "recipe.yaml").read_text())
    assert body["render"].pop("denoise_prefilter") == "fast" and body["render"]["denoiser"] == "none"
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))
    written = (old / "recipe.yaml").read_bytes()
    datagen("render", TINY, "--out", old, *TINY_ARGS)  # resumes: every scene is there, nothing rendered
    assert (old / "recipe.yaml").read_bytes() == written
    body["render"]["denoiser"] = "oidn"
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))
    _assert_fails(datagen("render", TINY, "--out", old, *TINY_ARGS, "--denoiser", "oidn", check=False),
                  "render.denoise_prefilter")


def _teabox_as(models: Path, oid: int) -> dict:
    """The shipped tea box's UV-textured PLY and texture written into `models` as object `oid`; returns
    its models_info entry."""
    models.mkdir(exist_ok=True)
    src = ROOT / "objects" / "models"
    ply = (src / "obj_000001.ply").read_bytes().replace(b"TextureFile obj_000001.png",
                                                        f"TextureFile obj_{oid:06d}.png".encode())
    (models / f"obj_{oid:06d}.ply").write_bytes(ply)
    (models / f"obj_{oid:06d}.png").write_bytes((src / "obj_000001.png").read_bytes())
    return json.loads((src / "models_info.json").read_text())["1"]


def test_user_models_folder_and_texture_folder_render(tmp_path):
    """A YCB-V-style models folder (textured PLY, own ids, no markers.json) and a folder of room images."""
    import cv2

    models = tmp_path / "models"
    (models / "models_info.json").write_text(json.dumps({"12": _teabox_as(models, 12)}))
    textures = tmp_path / "textures"
    textures.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(textures / "wood.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))

    def edit(d):
        d["objects"] = {"models_dir": str(models), "targets": [{"object": 12, "count": 1}],
                        "distractors": {"count": [0, 0]}}
        d["room"] = {"texture_dir": str(textures), "texture_prob": 1.0}
        d["scenes"] = 1
        d["cameras"]["views_per_scene"] = 1
    r = _recipe_variant(tmp_path, edit)
    out = tmp_path / "o"
    datagen("render", r, "--out", out, "--no-progress")
    sd = out / "train_pbr" / "000000"
    gt = json.loads((sd / "scene_gt.json").read_text())
    assert gt["0"][0]["obj_id"] == 12
    world = json.loads((sd / "scene_world.json").read_text())
    assert world["floor"]["kind"] == "image" and world["floor"]["image"].endswith("wood.png")
    assert (out / "models" / "obj_000012.png").is_file()
    assert len(json.loads((sd / "scene_markers.json").read_text())["0"]["marker"]) == 4  # generated layout


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
                cmd = (p / "cmdline").read_bytes()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid and b"spawn_main" in cmd:
                out.append(int(p.name))
    return out


def test_two_workers_with_one_killed_mid_scene_give_the_same_labels(tiny_dataset, tmp_path):
    out = tmp_path / "w2"
    cmd = [sys.executable, "-m", "datagen.cli", "render", str(TINY), "--out", str(out), *TINY_ARGS, "--workers", "2",
           "--threads", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and killed is None:
        if list((out / "train_pbr").glob(".tmp_*/rgb/000000.png")) if (out / "train_pbr").exists() else []:
            kids = _children(proc.pid)
            if kids:
                killed = kids[0]
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    _, err = proc.communicate(timeout=600)
    assert killed is not None, "no worker was caught mid-scene"
    assert proc.returncode == 0, err
    assert "a render worker died; retrying" in err
    assert labels(out) == labels(tiny_dataset)


def test_shards_together_equal_one_run(tiny_dataset, tmp_path):
    out = tmp_path / "sharded"
    for i in range(2):
        datagen("render", TINY, "--out", out, *TINY_ARGS, "--shard", f"{i}/2")
    assert labels(out) == labels(tiny_dataset)


def test_ray_executor_gives_the_same_labels(tiny_dataset, tmp_path):
    out = tmp_path / "ray"
    datagen("render", TINY, "--out", out, *TINY_ARGS, "--executor", "ray", "--threads", "1",
            "--max-scenes-per-worker", "1")
    assert labels(out) == labels(tiny_dataset)


def test_full_disk_gives_a_clear_error_and_keeps_completed_scenes(tmp_path):
    from datagen.bop.validate import validate
    with small_disk(tmp_path / "small", "1500k") as mnt:
        out = mnt / "ds"
        p = datagen("render", TINY, "--out", out, "--scenes", "40", "--no-progress", check=False)
        _assert_fails(p, "No space left on device", "complete and intact", "rerun the same command")
        done = [d for d in (out / "train_pbr").iterdir() if d.is_dir() and d.name.isdigit()]
        assert done, "some scenes fitted before the disk was full"
        assert not list((out / "train_pbr").glob(".tmp_*")), "no half scene left behind"
        rep = validate(out)
        assert rep.ok, rep.problems[:5]


def test_a_folder_rendered_before_a_recipe_field_existed_resumes(tiny_dataset, tmp_path):
    """A recipe.yaml without a field added later (at its default) is the same recipe, and it is left
    as written: the variants built from the render record its hash."""
    out = tmp_path / "ds"
    shutil.copytree(tiny_dataset, out)
    rfile = out / "recipe.yaml"
    body = yaml.safe_load(rfile.read_text())
    assert body["render"].pop("persistent_data") is True  # the default
    rfile.write_text(yaml.safe_dump(body, sort_keys=False))
    written = rfile.read_bytes()
    p = datagen("render", TINY, "--out", out, *TINY_ARGS)
    assert p.returncode == 0
    assert rfile.read_bytes() == written


def test_bench_quick_reports_stages_twins_and_raycast_labels(tiny_dataset, tmp_path):
    import json
    datagen("bench", tiny_dataset, "--out", tmp_path / "bench", "--quick")
    res = json.loads((tmp_path / "bench" / "bench.json").read_text())
    md = (tmp_path / "bench" / "bench.md").read_text()
    spv = res["render"]["seconds_per_view"]
    assert spv["render_rgb"] > 0 and "twin_regions" in spv
    assert 1.0 < res["render"]["twin_cost_ratio"] < 3.5
    d = res["raycast_labels"]["pixels_differing"]
    assert sum(d.values()) <= 1e-3 * res["raycast_labels"]["pixels"], d
    assert "three twins / one render" in md and "labels by ray casting" in md
    assert res["render"]["devices"] and "views per second" in md
    # the shipped remover in two processes at once: every image once, split between them
    two = res["remover_two"]
    assert two["processes"] == 2 and two["images"] == res["remover"]["images"] > 1 and two["images_per_second"] > 0
    assert "in 2 processes of one thread at once" in md
    # `datagen inpaint` as a user runs it, on the scenes linked five times: one thread, two processes, and
    # the default (one process of a thread per core for so few images)
    from datagen.inpaint.driver import image_threads
    cmd = res["inpaint_command"]
    t = image_threads(1)
    default = f"1 process x {t} thread{'s' if t > 1 else ''} (default)"
    assert set(cmd) == {"backend", "resolution", "1 process x 1 thread", "2 processes x 1 thread", default}, cmd
    n = len(list(tiny_dataset.glob("train_pbr/*/rgb_marker/*")))
    runs = [v for k, v in cmd.items() if "process" in k]
    assert all(v["images"] == 5 * n and v["ms_per_image"]["write"] > 0 for v in runs)
    assert all(v["images_per_second_once_started"] > v["images_per_second"] and v["start_seconds"] > 0 for v in runs)
    assert "once started" in md


def test_bench_reports_both_room_styles_and_the_sensors(tmp_path):
    """`make bench`'s style table on one tiny view each: both room styles, the colour camera and the
    stereo sensor render the same scene (the same labels) and report their seconds per view and the
    stages they add; the markdown names every row."""
    from datagen.bench import STYLES, bench_styles, markdown
    res = bench_styles(TINY, tmp_path, scenes=1, views=1)
    assert list(res) == list(STYLES)
    for name, st in res.items():
        assert st["views"] == 1 and st["seconds_per_view"] > 0 and st["twin_cost_ratio"] > 1, (name, st)
    assert res["realistic + stereo"]["stages"]["render_rgb_right"] > 0
    assert res["realistic + camera model"]["stages"]["camera_model"] > 0
    assert res["realistic"]["stages"]["render_rgb_right"] == res["realistic"]["stages"]["camera_model"] == 0
    gts = {(tmp_path / d / "train_pbr" / "000000" / "scene_gt.json").read_bytes()
           for d in ("style_realistic", "style_realistic_camera_model", "style_realistic_stereo")}
    assert len(gts) == 1
    md = markdown({"dataset": "x", "render": {"scenes": 0, "views": 0, "seconds_per_view": {}, "twin_cost_ratio": 1.0,
                                               "overhead_ratio": 1.0, "overhead_ratio_beauty_only": 1.0,
                                               "label_render_share": 0.0, "views_per_second": 0.0, "devices": []},
                   "masks_inpaint": {"backend": "telea", "resolution": "80x60", "markers_per_image": 0.0,
                                     "masks_ms_per_image": 0.0, "inpaint_ms_per_image": 0.0, "images_per_second": 0.0},
                   "styles": res})
    for name in STYLES:
        assert f"| {name} |" in md


def _peak_until_first_scene(out: Path, scenes: int) -> tuple[int, float]:
    """Peak resident memory (MiB, VmHWM) of a render until its first scene is in place, and the seconds
    that took; the render is then stopped with Ctrl-C."""
    p = subprocess.Popen([sys.executable, "-m", "datagen.cli", "render", str(TINY), "--out", str(out), *TINY_ARGS,
                          "--scenes", str(scenes), "--views", "1"], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    peak, t0 = 0, time.time()
    try:
        while p.poll() is None and time.time() - t0 < 300:
            try:
                status = Path(f"/proc/{p.pid}/status").read_text()
                peak = max(peak, int(status.split("VmHWM:")[1].split()[0]) // 1024)
            except (OSError, IndexError):
                pass
            if (out / "train_pbr" / "000000" / "scene_gt.json").is_file():
                break
            time.sleep(0.05)
        dt = time.time() - t0
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
    assert (out / "train_pbr" / "000000" / "scene_gt.json").is_file(), "the first scene was rendered"
    return peak, dt


def test_memory_does_not_grow_with_the_scene_count(tmp_path):
    """A million scenes (the most six-digit ids allow) start like two: the scene ids are a range and the
    jobs a generator. Measured: 407 MiB for both (the lists of jobs made it 1051 MiB and 270 s before the
    first scene); 100 MiB of margin covers allocator noise, far below the 640 MiB the lists took."""
    few, _ = _peak_until_first_scene(tmp_path / "few", 2)
    many, _ = _peak_until_first_scene(tmp_path / "many", 1_000_000)
    assert many - few < 100, (few, many)


def _hull_clearance(ds) -> list[float]:
    """Per view, the distance from the lens to the nearest target's convex hull (mm), from the labels."""
    import json
    import numpy as np
    import trimesh
    hulls = {}
    out = []
    for sd in sorted(p for p in (ds / "train_pbr").iterdir() if p.name.isdigit()):
        for im, insts in json.loads((sd / "scene_gt.json").read_text()).items():
            d = []
            for g in insts:
                o = g["obj_id"]
                if o not in hulls:
                    hulls[o] = trimesh.load(ds / "models" / f"obj_{o:06d}.ply", process=False).convex_hull
                R, t = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"])
                lens = R.T @ -t  # the camera centre in the model frame
                d.append(-float(hulls[o].nearest.signed_distance(lens[None])[0]))  # trimesh: inside positive
            out.append(min(d))
    return out


def test_cameras_keep_their_clearance_from_every_object(tmp_path):
    """Shell cameras 60-160 mm from a pile stand against (or inside) objects: with cameras.min_clearance_mm
    no lens comes within 50 mm of a target's hull; with 0 (the rule before the field) some do, and a
    camera that can never meet it is refused naming the field."""
    def close(clearance):
        def edit(d):
            d["cameras"].update({"distance_mm": [60, 160], "min_visib_fract": 0.0, "max_tries": 200,
                                 "min_clearance_mm": clearance})
            d["scenes"], d["cameras"]["views_per_scene"] = 1, 6
        return edit
    got = {}
    for c in (50.0, 0.0):
        out = tmp_path / f"c{c:g}"
        (tmp_path / f"r{c:g}").mkdir()
        datagen("render", _recipe_variant(tmp_path / f"r{c:g}", close(c)), "--out", out, "--resolution", "80x60",
                "--samples", "1", "--no-progress")
        got[c] = _hull_clearance(out)
    assert min(got[50.0]) >= 50.0 - 1e-6, got
    assert min(got[0.0]) < 50.0, got  # the check is what keeps them off
    def never(d):
        d["cameras"].update({"distance_mm": [1, 5], "lookat_jitter_mm": 0, "max_tries": 5})
        d["scenes"] = 1
    (tmp_path / "never").mkdir()
    p = datagen("render", _recipe_variant(tmp_path / "never", never), "--out", tmp_path / "n", *TINY_ARGS, check=False)
    _assert_fails(p, "5 of the tries had an object within cameras.min_clearance_mm=50 of the lens", out=tmp_path / "n")


def test_a_render_from_before_camera_clearance_resumes_only_without_it(tiny_dataset, tmp_path):
    """A recipe.yaml from before `cameras.min_clearance_mm` kept no clearance: it resumes with the field at 0,
    and resuming it under today's default is refused by the field's name."""
    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    body = yaml.safe_load((old / "recipe.yaml").read_text())
    assert body["cameras"].pop("min_clearance_mm") == 50.0
    (old / "recipe.yaml").write_text(yaml.safe_dump(body, sort_keys=False))
    _assert_fails(datagen("render", TINY, "--out", old, *TINY_ARGS, check=False), "cameras.min_clearance_mm")
    def off(d):
        d["cameras"]["min_clearance_mm"] = 0
    (tmp_path / "off").mkdir()
    datagen("render", _recipe_variant(tmp_path / "off", off), "--out", old, *TINY_ARGS)


def _distractor_folder(root: Path) -> Path:
    """A second BOP models folder: the shipped tea box's UV-textured PLY as obj 5, and a vertex-coloured
    binary PLY (a thick annulus trimesh makes) as obj 9."""
    import trimesh
    models = root / "other_models"
    info = _teabox_as(models, 5)
    ring = trimesh.creation.annulus(r_min=25.0, r_max=55.0, height=40.0, sections=48)
    ring.visual.vertex_colors = np.tile([200, 40, 30, 255], (len(ring.vertices), 1)).astype(np.uint8)
    (models / "obj_000009.ply").write_bytes(ring.export(file_type="ply", encoding="binary"))
    lo, hi = ring.bounds
    (models / "models_info.json").write_text(json.dumps({"5": info, "9": {
        "diameter": float(np.linalg.norm(hi - lo)), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
        "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}}))
    return models


def test_distractors_from_another_models_folder_render_where_scene_world_says(tmp_path):
    """objects.distractors.models_dir: another BOP folder's objects (UV-textured and vertex-coloured)
    are distractors; with retexture some wear a drawn material (here the printed family) instead of
    their colours. Rays cast at scene_world.json's meshes (the second folder's read from it) give
    Cycles' depth and masks, so each distractor stands and occludes where its record says; a folder
    without models_info.json is refused before anything is written."""
    from datagen.bench import bench_raycast_labels
    models = _distractor_folder(tmp_path)

    def edit(d):
        d["objects"]["distractors"] = {"count": [4, 4], "primitives": [], "models_dir": str(models),
                                       "retexture": 0.5, "families": ["printed"]}
        d["scenes"] = 1
    out = tmp_path / "o"
    datagen("render", _recipe_variant(tmp_path, edit), "--out", out, "--resolution", "160x120", "--no-progress")
    world = json.loads((out / "train_pbr" / "000000" / "scene_world.json").read_text())
    dis = [o for o in world["objects"] if o["role"] == "distractor"]
    assert len(dis) == 4 and all(o["models_dir"] == str(models.resolve()) and o["obj_id"] in (5, 9) for o in dis)
    assert {o["material"]["kind"] for o in dis} == {"texture", "family"}, [o["material"]["kind"] for o in dis]
    assert all(o["material"]["family"] == "printed" for o in dis if o["material"]["kind"] == "family")
    r = bench_raycast_labels(out, max_views=2)
    d = r["pixels_differing"]
    assert r["views"] == 2 and sum(d.values()) <= 1e-3 * r["pixels"], d
    (models / "models_info.json").unlink()
    bad = tmp_path / "bad"
    p = datagen("render", _recipe_variant(tmp_path, edit), "--out", bad, "--no-progress", check=False)
    _assert_fails(p, "models_info.json: not found", "objects.distractors.models_dir", out=bad)


def test_a_bop_dataset_camera_that_is_no_camera_is_named_before_anything_is_written(tmp_path):
    """`render --bop-dataset B` reads B/camera.json through the check every reader of a K shares: strings,
    a JSON list, focal lengths of 1e30 or 1e-9 px, a principal point a million pixels off and a width of
    320.7 are each a message naming the file and the field, and --out is never created."""
    bop = tmp_path / "B"
    shutil.copytree(ROOT / "objects" / "models", bop / "models")
    good = {"fx": 300.0, "fy": 300.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240, "depth_scale": 0.1}
    cases = [({**good, "fx": "abc"}, "field 'fx' is 'abc', not a number"), ([1, 2, 3], "JSON list, not an object"),
             ({**good, "fx": 1e30, "fy": 1e30}, "field of view"), ({**good, "cx": -1e6}, "cx=-1e+06"),
             ({**good, "fx": 1e-9, "fy": 1e-9}, "field of view"), ({**good, "width": 320.7}, "not a whole number")]
    for cam, needle in cases:
        (bop / "camera.json").write_text(json.dumps(cam))
        out = tmp_path / "o"
        p = datagen("render", ROOT / "blender_scenes" / "bop_pbr.yaml", "--bop-dataset", bop, "--out", out,
                    "--scenes", "1", "--views", "1", "--no-progress", check=False)
        _assert_fails(p, str(bop / "camera.json"), needle)
        assert p.returncode == 2 and not out.exists(), (cam, p.stderr)
