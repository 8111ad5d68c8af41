import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.errors import DatagenError
from datagen.recipe import load_recipe

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "blender_scenes").glob("*.yaml")))
def test_shipped_recipes_validate(name, tmp_path):
    over = None
    if name == "bop_pbr":  # made for a BOP dataset: the shipped models with a camera.json stand in for one
        import shutil
        shutil.copytree(ROOT / "objects" / "models", tmp_path / "models")
        (tmp_path / "camera.json").write_text('{"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0, '
                                              '"width": 640, "height": 480, "depth_scale": 1.0}')
        with pytest.raises(DatagenError, match="--bop-dataset DIR"):
            load_recipe(ROOT / "blender_scenes" / f"{name}.yaml")
        over = {"objects.bop_dataset": str(tmp_path)}
    r = load_recipe(ROOT / "blender_scenes" / f"{name}.yaml", over)
    assert r.objects.targets


def _write(tmp_path, text):
    p = tmp_path / "r.yaml"
    p.write_text(text)
    return p


BASE = "objects:\n  targets: [{object: teabox}]\n"


@pytest.mark.parametrize("extra, needles", [
    ("markers: {radius_mm: -1}\n", ["markers.radius_mm", "positive", "-1"]),
    ("cameras: {elevation_deg: [50, 10]}\n", ["cameras.elevation_deg", "above high"]),
    ("render: {resolution: [4, 4]}\n", ["render.resolution"]),
    ("render: {denoiser: optix}\n", ["render.denoiser: optix needs render.twins: full", "oidn"]),
    ("render: {twins: half}\n", ["render.twins", "influence", "full"]),
    ("lights: {colour: 3}\n", ["lights.colour", "unknown field"]),
    ("cameras: {distance_mm: [100, 9000]}\n", ["cameras.distance_mm", "room.size_mm"]),
    ("output: {rgb_format: tiff}\n", ["output.rgb_format", "tiff"]),
    ("render: {denoiser: optix, twins: full}\nsensor: {rgb: {model: realistic}}\n",
     ["sensor.rgb.model: realistic needs the linear light", "render.denoiser: oidn"]),
    ("sensor: {rgb: {jpeg_quality: [80, 90], defocus_fstop: [2, 4]}}\n",
     ["sensor.rgb", "defocus_fstop, jpeg_quality act only with model: realistic"]),
])
def test_bad_recipes_name_file_field_and_value(tmp_path, extra, needles):
    p = _write(tmp_path, BASE + extra)
    with pytest.raises(DatagenError) as e:
        load_recipe(p)
    msg = str(e.value)
    assert str(p) in msg
    for n in needles:
        assert n in msg


def test_overrides_are_validated(tmp_path):
    p = _write(tmp_path, BASE)
    assert load_recipe(p, {"render.samples": 3}).render.samples == 3
    assert load_recipe(p, {"sensor.rgb.model": "realistic"}).sensor.rgb.model == "realistic"  # nested sections
    with pytest.raises(DatagenError, match="render.samples"):
        load_recipe(p, {"render.samples": 0})


# Out-of-range values for numbers of every kind a recipe holds (counts, sizes, radii, resolutions,
# strengths, colours, times, seeds); each value is past its bound by far more than any rounding, and the
# recipe is otherwise the valid BASE, so the error can only come from that field.
OUT_OF_RANGE = [
    ("scenes: 1000000000\n", "scenes"),
    ("scenes: 0\n", "scenes"),
    ("name: " + "x" * 300 + "\n", "name"),
    ("objects: {targets: [{object: teabox, count: 1000}]}\n", "objects.targets.0.count"),
    ("objects: {targets: [{object: teabox}], distractors: {count: [1, 1000]}}\n", "objects.distractors.count"),
    ("objects: {targets: [{object: teabox}], distractors: {size_mm: [10, 1e9]}}\n", "objects.distractors.size_mm"),
    ("room: {size_mm: [3000, 3000, 1e12]}\n", "room.size_mm"),
    ("room: {pattern_scale: [0, 10]}\n", "room.pattern_scale"),
    ("room: {texture_prob: 2}\n", "room.texture_prob"),
    ("lights: {ceiling_strength: [1, 1e9]}\n", "lights.ceiling_strength"),
    ("lights: {point_color: [[0, 1], [0, 1], [0, 7]]}\n", "lights.point_color"),
    ("lights: {point_radius_mm: [0, 1e12]}\n", "lights.point_radius_mm"),
    ("physics: {max_time_s: 1e9}\n", "physics.max_time_s"),
    ("physics: {friction: [0.5, 1e6]}\n", "physics.friction"),
    ("physics: {settle_frames: 1000000000}\n", "physics.settle_frames"),
    ("physics: {drop_height_mm: [0, 1e12]}\n", "physics.drop_height_mm"),
    ("cameras: {views_per_scene: 1000000}\n", "cameras.views_per_scene"),
    ("cameras: {max_tries: 1000000000}\n", "cameras.max_tries"),
    ("cameras: {inplane_deg: [-720, 0]}\n", "cameras.inplane_deg"),
    ("cameras: {lookat_jitter_mm: 1e12}\n", "cameras.lookat_jitter_mm"),
    ("render: {resolution: [100000, 480]}\n", "render.resolution"),
    ("render: {samples: 1000000000}\n", "render.samples"),
    ("render: {max_bounces: 100000}\n", "render.max_bounces"),
    ("render: {threads: 100000}\n", "render.threads"),
    ("render: {seed: 100000000000}\n", "render.seed"),
    ("render: {adaptive_threshold: 5}\n", "render.adaptive_threshold"),
    ("render: {intrinsics: {fx: 1e12, fy: 500, cx: 320, cy: 240}}\n", "render.intrinsics.fx"),
    ("render: {intrinsics: {fx: .nan, fy: 500, cx: 320, cy: 240}}\n", "render.intrinsics.fx"),
    ("render: {intrinsics: {fx: 500, fy: 500, cx: .inf, cy: 240}}\n", "render.intrinsics.cx"),
    ("markers: {radius_mm: 1e6}\n", "markers.radius_mm"),
    ("markers: {random_count: [1, 1000000]}\n", "markers.random_count"),
    ("markers: {max_tries: 1000000000}\n", "markers.max_tries"),
    ("markers: {material: {grey: [0.5, 3]}}\n", "markers.material.grey"),
    ("sensor: {stereo_baseline_mm: 1e9}\n", "sensor.stereo_baseline_mm"),
    ("sensor: {stereo_block_px: 4}\n", "sensor"),
    ("sensor: {rgb: {exposure_ev: [-100, 0]}}\n", "sensor.rgb.exposure_ev"),
    ("sensor: {rgb: {full_well_e: [1, 1e12]}}\n", "sensor.rgb.full_well_e"),
    ("sensor: {rgb: {motion_blur_px: [0, 1e6]}}\n", "sensor.rgb.motion_blur_px"),
    ("sensor: {rgb: {defocus_fstop: [0, 2]}}\n", "sensor.rgb.defocus_fstop"),
    ("sensor: {rgb: {jpeg_quality: [50, 1000]}}\n", "sensor.rgb.jpeg_quality"),
    ("output: {depth_scale: 1e-9}\n", "output.depth_scale"),
    ("output: {jpg_quality: 1000}\n", "output.jpg_quality"),
]


@pytest.mark.parametrize("extra, field", OUT_OF_RANGE, ids=[f for _, f in OUT_OF_RANGE])
def test_every_number_has_a_bound_named_in_the_message(tmp_path, extra, field):
    text = extra if extra.startswith("objects:") else BASE + extra
    p = _write(tmp_path, text)
    with pytest.raises(DatagenError) as e:
        load_recipe(p)
    assert str(p) in str(e.value) and f"field '{field}" in str(e.value), str(e.value)


def test_an_oversized_recipe_is_refused_before_it_is_parsed(tmp_path):
    """A sparse 2 GB file (no disk used): refused from its size in well under a second, where parsing
    it would take minutes; 2 s allows for a slow shared machine."""
    p = tmp_path / "huge.yaml"
    with open(p, "wb") as f:
        f.truncate(2 << 30)
    t0 = time.perf_counter()
    with pytest.raises(DatagenError, match="larger than any recipe"):
        load_recipe(p)
    assert time.perf_counter() - t0 < 2


CAPTURE = ["capture", "m", "--images", "i", "--out", "o", "--markers", "k.json", "--transform", "t.json"]
# Command-line numbers: each flag with a value past its bound exits 2 naming the flag, before any work.
FLAGS = [
    (["render", "r.yaml", "--out", "o", "--threads", "100000"], "--threads"),
    (["render", "r.yaml", "--out", "o", "--workers", "0"], "--workers"),
    (["render", "r.yaml", "--out", "o", "--workers", "100000"], "--workers"),
    (["render", "r.yaml", "--out", "o", "--max-scenes-per-worker", "0"], "--max-scenes-per-worker"),
    (["render", "r.yaml", "--out", "o", "--shard", "0/1000000000"], "--shard"),
    (["render", "r.yaml", "--out", "o", "--gpus", "0,1000"], "--gpus"),
    (["masks", "d", "--dilations", "4,100000"], "--dilations"),
    (["masks", "d", "--dilations", "-1"], "--dilations"),
    (["masks", "d", "--depth-tol-rel", "nan"], "--depth-tol-rel"),
    (["masks", "d", "--depth-tol-rel", "1e9"], "--depth-tol-rel"),
    (["inpaint", "d", "--max-images", "0"], "--max-images"),
    (["fidelity", "d", "--out", "o", "--max-images", "-5"], "--max-images"),
    (["bench-pose", "d", "--out", "o", "--epochs", "1000000000"], "--epochs"),
    (["bench-pose", "d", "--out", "o", "--seed", "-1"], "--seed"),
    (["validate", "d", "--max-problems", "-1"], "--max-problems"),
    (["train", "d", "--out", "o", "--epochs", "0"], "--epochs"),
    (["train", "d", "--out", "o", "--epochs", "1000000000"], "--epochs"),
    (["train", "d", "--out", "o", "--batch", "10000000"], "--batch"),
    (["train", "d", "--out", "o", "--batch", "1"], "--batch"),  # batch norm: every step would be skipped
    (["train", "d", "--out", "o", "--ema", "1.5"], "--ema"),
    (["train", "d", "--out", "o", "--ema", "nan"], "--ema"),
    (["train", "d", "--out", "o", "--lr", "inf"], "--lr"),
    (["train", "d", "--out", "o", "--lr", "0"], "--lr"),
    (["train", "d", "--out", "o", "--seed", "100000000000"], "--seed"),
    (["evaluate", "--dataset", "d", "--results", "r.csv", "--symmetric", "10000000"], "--symmetric"),
    (CAPTURE + ["--depth-scale", "1e6"], "--depth-scale"),
    (CAPTURE + ["--input-depth-scale", "-1"], "--input-depth-scale"),
    (CAPTURE + ["--max-image-size", "1000000000"], "--max-image-size"),
    (CAPTURE + ["--fit-max-rms", "nan"], "--fit-max-rms"),
    (CAPTURE + ["--blank-pixels", "2"], "--blank-pixels"),
]


@pytest.mark.parametrize("argv, flag", FLAGS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in FLAGS])
def test_every_numeric_flag_has_a_bound_named_in_the_message(capsys, argv, flag):
    from datagen.cli import build_parser
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"argument {flag}" in err and "Traceback" not in err, err


def test_render_a_billion_scenes_is_refused_at_once_in_flat_memory(tmp_path):
    """The tester's command: it used to build a list of every scene id (4 GB in 14 s). Now it stops in the
    recipe check. Bounds: 30 s covers the CLI's imports (bpy included) on a loaded 2-core machine, 1 GiB
    of peak memory is a quarter of what the list took and several times what the imports take."""
    out = tmp_path / "X"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _RSS_CHILD, "render", str(ROOT / "blender_scenes" / "tiny.yaml"),
                        "--out", str(out), "--scenes", "1000000000", "--views", "1", "--no-progress"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    dt = time.perf_counter() - t0
    rc, rss_mb = p.stdout.split()[-2:]
    assert int(rc) == 2 and "Traceback" not in p.stderr, p.stderr
    assert "field 'scenes' (set by --scenes)" in p.stderr and "1000000" in p.stderr, p.stderr
    assert dt < 30 and float(rss_mb) < 1024, (dt, rss_mb)
    assert not out.exists(), "nothing was written"


# runs the CLI in-process and prints its exit code and peak resident memory (MiB). The peak is the process's
# own (VmHWM of its address space): ru_maxrss keeps across exec the high-water mark of the address space the
# process was spawned from (with vfork, the test runner's, ~1 GB late in a suite), so it measures the parent.
_RSS_CHILD = """
import resource, sys
from datagen.cli import main
rc = main(sys.argv[1:])
try:
    with open("/proc/self/status") as f:
        peak = next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM:")) / 1024
except (OSError, StopIteration):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(rc, peak)
"""


def test_cycles_view_seeds_stay_within_blenders_limit():
    """A view's Cycles seed is the scene's plus its index, wrapped past Blender's limit (2^31 - 1, which
    bpy checks): every seed within the limit is unchanged, so no dataset rendered before changes."""
    import bpy

    from datagen.scene import CYCLES_SEED_MAX, cycles_view_seed
    assert bpy.context.scene.cycles.bl_rna.properties["seed"].hard_max == CYCLES_SEED_MAX
    assert cycles_view_seed(12345, 4) == 12349
    assert cycles_view_seed(CYCLES_SEED_MAX - 4, 4) == CYCLES_SEED_MAX
    assert cycles_view_seed(CYCLES_SEED_MAX - 1, 5) == 3
    assert all(0 <= cycles_view_seed(CYCLES_SEED_MAX - 1, i) <= CYCLES_SEED_MAX for i in range(1000))
