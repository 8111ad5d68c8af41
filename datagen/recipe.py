"""Recipes: pydantic models of `blender_scenes/*.yaml`, validated with messages naming the field.

Units: millimetres and degrees everywhere in a recipe (Blender's metres appear only inside
`datagen.render`). Ranges are `[low, high]` and sampled uniformly.

Every number has a bound that means something (a BOP id has six digits, a colour is in 0..1, a
room fits in a building), so an absurd value stops before anything is rendered or allocated, with a
message naming the field.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import DatagenError
from .fileio import check_size
from .guard import MAX_IDS, MAX_SEED

Range = tuple[float, float]
IntRange = tuple[int, int]


def _check_range(v, lo=None, hi=None):
    a, b = v
    if a > b:
        raise ValueError(f"range low {a} is above high {b}")
    if lo is not None and a < lo:
        raise ValueError(f"must be >= {lo}")
    if hi is not None and b > hi:
        raise ValueError(f"must be <= {hi}")
    return v


def ranges(**bounds):
    """The validator of a model's [low, high] fields: field name -> the (lo, hi) it must lie within
    (None: unbounded on that side); an optional field left unset (None) passes."""
    def check(cls, v, info):
        return v if v is None else _check_range(v, *bounds[info.field_name])
    return field_validator(*bounds)(classmethod(check))


MAX_VIEWS = 1000  # one scene's views share one Blender process and one label file per scene
MAX_MM = 100_000.0  # 100 m: larger than any room the renderer is meant for
RECIPE_MAX_BYTES = 1 << 20  # a recipe is a page of YAML; a larger file is not one


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TargetSpec(Strict):
    object: str | int = Field(description="library name (teabox), obj_id, or obj_XXXXXX")
    count: int = Field(1, ge=1, le=20)


def _check_families(v):
    from .appearance import FAMILIES
    bad = [f for f in v if f not in FAMILIES]
    if bad:
        raise ValueError(f"unknown material famil{'y' if len(bad) == 1 else 'ies'} {bad}; choose from {list(FAMILIES)}")
    if not v or len(v) > 100:
        raise ValueError(f"between 1 and 100 material families are needed; choose from {list(FAMILIES)}")
    return v


class DistractorSpec(Strict):
    count: IntRange = (3, 6)
    primitives: list[str] = Field(["box", "sphere", "cylinder", "cone", "torus", "capsule"], max_length=100)
    library: list[str | int] = Field(default_factory=list, max_length=100,
                                     description="library objects used as distractors")
    models_dir: Optional[Path] = Field(None, description=(
        "a second BOP models folder (obj_XXXXXX.ply + models_info.json), e.g. another dataset's objects "
        "or the shipped objects/models: every one of its objects is a distractor candidate beside "
        "`library` (relative to the recipe file)"))
    retexture: float = Field(0.0, ge=0.0, le=1.0, description=(
        "chance that a model distractor (library or models_dir) wears a random material of `families` "
        "(realistic style) or a random pattern (randomised) instead of its own colours, so that a known "
        "shape in an unknown dress is a distractor too"))
    size_mm: Range = (30.0, 120.0)
    families: list[str] = Field(["plastic", "metal", "wood", "paper", "fabric", "concrete"], description=(
        "material families of the primitive (and retextured) distractors in the realistic style (room.style)"))

    @field_validator("families")
    @classmethod
    def _f(cls, v):
        return _check_families(v)

    _ranges = ranges(
        count=(0, 50),
        size_mm=(1.0, 2000.0),
    )

    @field_validator("primitives")
    @classmethod
    def _p(cls, v):
        from .procedural import PRIMITIVES
        bad = [p for p in v if p not in PRIMITIVES]
        if bad:
            raise ValueError(f"unknown primitive(s) {bad}; choose from {list(PRIMITIVES)}")
        return v


class ObjectsCfg(Strict):
    bop_dataset: Optional[Path] = Field(None, description=(
        "a BOP dataset folder (models/ with models_info.json, camera.json): its models are the library, "
        "every one of its objects a target unless targets are given, and its camera.json the camera unless "
        "render.intrinsics or render.camera_json is set (docs/render.md, 'Training data for a BOP dataset')"))
    models_dir: Optional[Path] = Field(None, description="BOP models folder; default: the shipped objects/models")
    targets: list[TargetSpec] = Field(default_factory=list, max_length=1000, description=(
        "objects labelled in every scene (at least one; with bop_dataset, default: all of its objects)"))
    targets_per_scene: Optional[IntRange] = Field(None, description=(
        "a random subset of this many of the targets in each scene (default: all of them), as BOP's PBR "
        "training sets draw a dataset's objects"))
    distractors: DistractorSpec = DistractorSpec()

    @model_validator(mode="after")
    def _t(self):
        if not self.targets and self.bop_dataset is None:
            raise ValueError("targets: at least one target object is needed (or objects.bop_dataset, or "
                             "`datagen render --bop-dataset DIR`: a BOP dataset whose objects are all targets)")
        n = sum(t.count for t in self.targets)
        if self.targets_per_scene is not None:
            lo, hi = self.targets_per_scene
            if not 1 <= lo <= hi or (self.targets and hi > n):
                raise ValueError(f"targets_per_scene {list(self.targets_per_scene)} must be a range within 1.."
                                 f"{n or 'the number of targets'}")
        if n > 50 and (self.targets_per_scene is None or self.targets_per_scene[1] > 50):
            raise ValueError(f"targets: {n} target instances per scene; at most 50 (use targets_per_scene to "
                             f"draw a subset of a larger set)")
        return self


class RoomCfg(Strict):
    size_mm: tuple[float, float, float] = (3000.0, 3000.0, 2500.0)
    style: Literal["realistic", "randomised"] = Field("realistic", description=(
        "realistic: physically based procedural families (wood, concrete, plaster, tiles, fabric, metal, "
        "plastic, paper) with low-saturation palettes for floor, walls and primitive distractors; randomised: "
        "saturated noise/checker/stripe patterns (domain randomisation, the look before realistic)"))
    floor_families: list[str] = Field(["wood", "concrete", "tiles", "fabric"], description=(
        "material families of the floor (realistic style)"))
    wall_families: list[str] = Field(["plaster", "plaster", "concrete", "tiles", "wood", "paper"], description=(
        "material families of the walls (realistic style); a family listed twice is drawn twice as often"))
    texture_dir: Optional[Path] = Field(None, description=(
        "folder of images (colour only) and/or PBR texture folders (one per material: basecolor/albedo, "
        "roughness, normal, optional metallic and AO maps, ambientCG or Poly Haven naming) for floor and walls"))
    texture_prob: float = Field(0.5, ge=0, le=1, description="chance a surface uses a texture when texture_dir is set")
    pattern_scale: Range = Field((2.0, 30.0), description="randomised style: pattern frequency per metre")
    roughness: Range = Field((0.3, 1.0), description="randomised style: surface roughness")

    @field_validator("floor_families", "wall_families")
    @classmethod
    def _f(cls, v):
        return _check_families(v)

    @field_validator("size_mm")
    @classmethod
    def _s(cls, v):
        if min(v) <= 500 or max(v) > MAX_MM:
            raise ValueError(f"each room dimension must exceed 500 mm and be at most {MAX_MM:.0f} mm")
        return v

    _ranges = ranges(roughness=(0, 1))

    @field_validator("pattern_scale")
    @classmethod
    def _p(cls, v):
        if v[0] <= 0:
            raise ValueError("pattern scales must be positive")
        return _check_range(v, 0, 1000)


class LightsCfg(Strict):
    ceiling_strength: Range = Field((1.0, 4.0), description="emission strength of the ceiling panel")
    ceiling_color: tuple[Range, Range, Range] = Field(((0.8, 1.0), (0.8, 1.0), (0.8, 1.0)), description=(
        "RGB ranges of the ceiling panel when the lights' colour is rgb"))
    point_strength_w: Range = Field((50.0, 300.0), description="point light power (W)")
    point_color: tuple[Range, Range, Range] = Field(((0.7, 1.0), (0.7, 1.0), (0.7, 1.0)), description=(
        "RGB ranges of the point light when the lights' colour is rgb"))
    point_height_mm: Range = (800.0, 2000.0)
    point_radius_mm: Range = Field((0.0, 1200.0), description="distance of the point light from the room's axis")
    color: Literal["auto", "temperature", "rgb"] = Field("auto", description=(
        "colour of the ceiling and point lights: temperature (black body, temperature_k), rgb (ceiling_color, "
        "point_color), auto: temperature in the realistic style, rgb in the randomised one"))
    temperature_k: Range = Field((3500.0, 6500.0), description=(
        "colour temperature range (K), warm-white lamps to daylight; 2700 K lamps look orange with no camera "
        "white balance (none yet)"))
    ceiling_prob: float = Field(1.0, ge=0, le=1, description="chance a scene has the ceiling panel")
    point_prob: float = Field(1.0, ge=0, le=1, description="chance a scene has the point light")
    hdri_prob: Optional[float] = Field(None, ge=0, le=1, description=(
        "chance a scene is lit by an HDRI: an open scene (a floor 8 times the room's, no walls or ceiling) under "
        "the map's sky, sun and lamps, its surroundings as the background; null: 0.5 in the realistic style, 0 "
        "in the randomised one. A scene drawn with no light at all keeps the ceiling panel"))
    hdri_dir: Optional[Path] = Field(None, description=(
        "folder of equirectangular .exr/.hdr maps (2:1); default: the eight CC0 maps shipped with bpy"))
    hdri_strength: Range = Field((0.5, 2.0), description=(
        "HDRI strength relative to its own mean upper-hemisphere radiance: 1 lights like a uniform sky of "
        "radiance 1 (the ceiling panel's strength unit), whatever the map's exposure"))
    hdri_rotation_deg: Range = Field((0.0, 360.0), description="HDRI turn about the vertical axis (deg)")

    _ranges = ranges(
        ceiling_strength=(0, 1000),  # emission strength; 1-4 lights a room
        point_strength_w=(0, 100_000),
        hdri_strength=(0, 1000),  # relative to the map's own sky radiance
        temperature_k=(1000.0, 20000.0),  # black-body colour temperature (K)
        hdri_rotation_deg=(-720.0, 720.0),  # a turn or two either way
        point_height_mm=(0, MAX_MM),
        point_radius_mm=(0, MAX_MM),
    )

    @field_validator("ceiling_color", "point_color")
    @classmethod
    def _col(cls, v):
        for channel in v:
            _check_range(channel, 0, 1)  # linear RGB reflectance-like factors
        return v


class PhysicsCfg(Strict):
    drop_region_mm: tuple[float, float] = (250.0, 250.0)
    drop_height_mm: Range = (100.0, 600.0)
    target_rest: Literal["free", "upright", "prior"] = Field("free", description=(
        "how the targets come to rest: free (dropped in a random orientation), upright (standing on the "
        "base their models' -z faces, turned at random about the vertical, dropped from upright_drop_mm), as "
        "LM and LM-O photograph them, or prior (each object's up direction drawn about the one rest_prior "
        "gives, with its spread, then turned about the vertical) (docs/render.md, 'How objects rest'); "
        "distractors always drop free"))
    upright_drop_mm: Range = Field((10.0, 60.0), description=(
        "an upright (or prior) target's lowest point above the floor at the drop"))
    rest_prior: Optional[Path] = Field(None, description=(
        "target_rest: prior: a rest_prior.json that `datagen real-test` writes from a real split (each "
        "object's up direction in its frame and the spread about it, degrees)"))
    friction: Range = (0.5, 0.9)
    linear_damping: Range = (0.05, 0.2)
    angular_damping: Range = (0.05, 0.2)
    fps: int = Field(60, ge=10, le=1000)
    substeps: int = Field(10, ge=1, le=100)
    max_time_s: float = Field(8.0, gt=0, le=120, description="simulated seconds per scene at most")
    min_time_s: float = Field(0.5, ge=0, le=120)
    settle_linear_mm_s: float = Field(2.0, gt=0, le=10_000, description="absolute speed below which an object is at rest")
    settle_angular_deg_s: float = Field(2.0, gt=0, le=36_000)
    settle_frames: int = Field(10, ge=1, le=10_000, description="consecutive frames at rest")
    sleep_linear_mm_s: float = Field(20.0, ge=0, le=10_000, description="Bullet deactivation: slower than this for 2 s sleeps")
    sleep_angular_deg_s: float = Field(20.0, ge=0, le=36_000)
    settle_after_s: float = Field(1.5, gt=0, le=120, description="when strong damping starts (Bullet has no rolling friction)")
    settle_damping: float = Field(0.99, ge=0, le=1, description="linear and angular damping from settle_after_s on")

    @field_validator("drop_region_mm")
    @classmethod
    def _dr(cls, v):
        if min(v) <= 0:
            raise ValueError("both sides must be positive")
        return v

    _ranges = ranges(
        drop_height_mm=(0, MAX_MM),
        upright_drop_mm=(0, MAX_MM),
        friction=(0, 10),  # Bullet's friction coefficient; real materials are below 2
        linear_damping=(0, 1),
        angular_damping=(0, 1),
    )

    @model_validator(mode="after")
    def _rest(self):
        if (self.target_rest == "prior") != (self.rest_prior is not None):
            raise ValueError("physics.target_rest: prior and physics.rest_prior go together (rest_prior: the "
                             "rest_prior.json of `datagen real-test`)")
        return self

    @model_validator(mode="after")
    def _times(self):
        if self.min_time_s > self.max_time_s:
            raise ValueError(f"physics.min_time_s {self.min_time_s} is above physics.max_time_s {self.max_time_s}")
        return self


class CamerasCfg(Strict):
    views_per_scene: int = Field(5, ge=1, le=MAX_VIEWS)
    distance_mm: Range = (400.0, 900.0)
    elevation_deg: Range = (15.0, 80.0)
    inplane_deg: Range = (-20.0, 20.0)
    lookat_jitter_mm: float = Field(40.0, ge=0, le=MAX_MM)
    min_visib_fract: float = Field(0.3, ge=0, le=1, description="the looked-at target must be at least this visible")
    min_clearance_mm: float = Field(50.0, ge=0, le=MAX_MM, description=(
        "every object's convex hull keeps at least this distance from the camera: a camera inside or against "
        "an object (as a shell camera among a dense pile can be) sees no real image, and its labels put an "
        "object at the lens; 0 turns the check off (renders from before this field had none)"))
    max_tries: int = Field(50, ge=1, le=10_000)

    _ranges = ranges(
        distance_mm=(1.0, None),
        elevation_deg=(-89.0, 89.9),
        inplane_deg=(-180.0, 180.0),
    )


class IntrinsicsCfg(Strict):
    fx: float = Field(gt=0, le=1e6)
    fy: float = Field(gt=0, le=1e6)
    cx: float = Field(ge=-1e5, le=1e5)
    cy: float = Field(ge=-1e5, le=1e5)


class RenderCfg(Strict):
    resolution: tuple[int, int] = (640, 480)
    intrinsics: Optional[IntrinsicsCfg] = None
    hfov_deg: float = Field(60.0, gt=1, lt=179, description="used when intrinsics and camera_json are unset")
    camera_json: Optional[Path] = Field(None, description="a BOP camera.json to take K and resolution from")
    samples: int = Field(8, ge=1, le=65_536)
    adaptive_threshold: float = Field(0.0, ge=0, le=1, description="Cycles noise threshold; 0 disables adaptive sampling")
    denoiser: Literal["none", "oidn", "optix"] = Field("none", description=(
        "denoiser with albedo and normal guides, the same for the three twins: oidn (OpenImageDenoise, "
        "on the CPU or the rendering GPU; each twin is composited from its noisy borders first and then "
        "denoised whole, so influence twins agree with full ones) or optix (Cycles' own, --device optix, "
        "full twins only)"))
    denoise_prefilter: Literal["fast", "accurate"] = Field("fast", description=(
        "how the denoiser treats its albedo and normal guides: fast takes them as rendered (first-hit "
        "passes, already clean at 8 samples), accurate denoises them first (two more OIDN passes: about 5x "
        "the time on a CPU); see docs/render.md, 'Image noise and the denoiser'"))
    max_bounces: int = Field(2, ge=0, le=1024)  # Cycles' own limit
    light_tree: bool = Field(False, description="Cycles light tree; slower for rooms with two lights")
    threads: int = Field(0, ge=0, le=1024, description="0: all cores")
    persistent_data: bool = Field(True, description=(
        "Cycles persistent data: keep the scene's BVH and images between the renders of a scene (see "
        "`make bench`: 5 % faster, identical output; off re-syncs the scene for every render)"))
    twins: Literal["influence", "full"] = Field("influence", description=(
        "influence: render each marker twin only inside the pixels its markers can change (silhouette, "
        "shadows from every light, surfaces within 12 marker radii) and composite it onto the markerless "
        "render; full: render every twin in full (see docs/render.md, 'Influence twins: cost and bound')"))
    seed: int = Field(0, ge=0, le=MAX_SEED)
    device: Literal["auto", "cpu", "cuda", "optix", "hip", "oneapi", "metal"] = Field("auto", description=(
        "Cycles device: auto takes OptiX, then CUDA, HIP, oneAPI, Metal, then the CPU; a run option, "
        "not part of the dataset's identity (a render may resume on another device)"))

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if min(v) < 8 or max(v) > 8192:
            raise ValueError("width and height must be in 8..8192")
        return v

    @model_validator(mode="after")
    def _denoised_twins(self):
        if self.denoiser == "optix" and self.twins == "influence":
            raise ValueError(
                "render.denoiser: optix needs render.twins: full. Cycles denoises each render over the frame "
                "it sees, so a twin denoised inside its borders differs from the full twin everywhere inside "
                "them (1-2/255 mean, up to 18/255); use denoiser: oidn (denoised after compositing), or "
                "twins: full")
        return self


class MarkerMaterialCfg(Strict):
    grey: Range = (0.55, 0.95)
    roughness: Range = (0.15, 0.5)
    specular: Range = (0.3, 0.8)

    _ranges = ranges(grey=(0, 1), roughness=(0, 1), specular=(0, 1))  # Principled BSDF factors


class MarkersCfg(Strict):
    fixed: bool = True
    random_count: IntRange = (1, 5)
    radius_mm: float = Field(6.0, le=100, description="sphere radius; the paper's scripts used 12 mm spheres")
    min_gap_mm: float = Field(2.0, ge=0, le=100, description="clearance between random markers and anything else")
    max_tries: int = Field(200, ge=1, le=10_000)
    material: MarkerMaterialCfg = MarkerMaterialCfg()
    indirect: bool = Field(False, description=(
        "markers seen by diffuse and glossy rays too (their reflections, bounced light and indirect "
        "occlusion, ~1/255 near a 6 mm marker) and shadowing bounced light; off, a marker changes only its "
        "silhouette and the shadows and neighbourhood the camera sees, so influence twins equal full twins "
        "(see docs/render.md, twins)"))
    bounce_shadows: bool = Field(False, description=(
        "markers seen by shadow rays of every path vertex, not only the camera's hits: the light that "
        "surfaces in their shadows bounce on is shadowed too, and single paths of it land anywhere in the "
        "frame (the twins' regions miss them; renders from before this field did so); with indirect: true "
        "they always are"))

    @field_validator("radius_mm")
    @classmethod
    def _r(cls, v):
        if not v > 0:
            raise ValueError("marker radius must be positive")
        return v

    _ranges = ranges(random_count=(0, 50))


class RgbSensorCfg(Strict):
    """The colour camera after the lens: what a real camera does to the light Cycles computes.

    `realistic` renders linear light and, per view, applies exposure and white-balance error, motion
    blur from camera shake, and signal-dependent sensor noise (Poisson shot noise of `full_well_e`
    electrons at linear 1.0, plus Gaussian read noise), all in linear light before the scene's tone
    curve, then optional JPEG compression; Cycles renders the optional defocus. Each view's draws and
    noise field are shared by its three twins, so they still differ only near the markers.
    """
    model: Literal["ideal", "realistic"] = Field("ideal", description="ideal: the render as Cycles makes it")
    auto_exposure: bool = Field(True, description=(
        "average metering of each view's markerless image (after white balance), applied to its three twins: "
        "its mean luminance is brought to exposure_target, as a camera's auto exposure does, before the "
        "exposure error; off: the light as the scene's lamps and HDRI give it"))
    exposure_target: float = Field(0.18, gt=0.0, le=1.0, description="the metered mean luminance, linear (0.18: middle grey)")
    exposure_ev: Range = Field((-0.5, 0.5), description="exposure error, stops (x 2^ev in linear light)")
    auto_white_balance: bool = Field(True, description=(
        "grey-world white balance of each view's markerless image, applied to its three twins (a real "
        "camera's auto white balance: a 3500 K lamp no longer tints the image orange)"))
    white_balance: Range = Field((0.92, 1.08), description="red and blue gain errors against green, drawn apart")
    full_well_e: Range = Field((4000.0, 20000.0), description="electrons at linear 1.0: shot noise sigma = sqrt(x / e)")
    read_noise_e: Range = Field((2.0, 8.0), description="read noise, electrons (Gaussian)")
    motion_blur_px: Range = Field((0.0, 1.5), description="blur streak length (px) from camera shake, random direction")
    defocus_fstop: Optional[Range] = Field(None, description=(
        "Cycles depth of field focused on the looked-at target at this f-number (lens from the "
        "intrinsics); null: everything sharp"))
    jpeg_quality: Optional[IntRange] = Field(None, description="JPEG quality each view is compressed at; null: none")

    # what each range may span: stops, gains, electrons, pixels, f-numbers, JPEG's scale
    _ranges = ranges(exposure_ev=(-10, 10), white_balance=(0.25, 4), full_well_e=(10, 1e7), read_noise_e=(0, 1e4),
                     motion_blur_px=(0, 64), defocus_fstop=(0.5, 128), jpeg_quality=(1, 100))

    @model_validator(mode="after")
    def _used(self):
        unused = [k for k, f in type(self).model_fields.items()  # a written recipe holds every default
                  if k != "model" and self.model == "ideal" and getattr(self, k) != f.default]
        if unused:
            raise ValueError(f"{', '.join(unused)} act only with model: realistic (the ideal camera writes Cycles' "
                             f"image as it is); set model: realistic or remove them")
        return self


class SensorCfg(Strict):
    depth: Literal["exact", "kinect_azure", "stereo"] = Field("exact", description=(
        "exact: only the exact depth/; kinect_azure: also depth_sensor/ (and depth_sensor_marker/, "
        "depth_sensor_markeraug/), a time-of-flight model (datagen/sensors.py): lateral shifts, distance-"
        "dependent axial noise, holes on dark and grazing surfaces and outside the range; stereo: the same "
        "folders from a second camera stereo_baseline_mm to the right (each twin rendered there too) and "
        "OpenCV's semi-global matching; labels stay exact"))
    stereo_baseline_mm: float = Field(50.0, ge=5, le=1000, description="stereo: the right camera's offset (mm)")
    stereo_block_px: int = Field(5, ge=3, le=21, description="stereo: the matching block size (odd, px)")
    lateral_sigma_px: float = Field(0.25, ge=0, le=5, description="Gaussian lateral shift of each depth pixel (px)")
    axial_sigma_mm: tuple[float, float, float] = Field((0.5, 0.233, 0.267), description=(
        "axial noise sigma = a + b z + c z^2 (mm, z in m): 0.6 mm at 0.4 m, 1 mm at 1 m, 3.6 mm at 3 m"))
    dark_below: float = Field(0.04, ge=0, le=1, description="no depth where the image's grey level is below this (0-1)")
    grazing_deg: float = Field(80.0, gt=0, le=90, description="no depth where the surface is seen this far off its normal")
    range_mm: Range = Field((250.0, 5460.0), description="working range (mm); no depth outside it")
    rgb: RgbSensorCfg = RgbSensorCfg()

    @model_validator(mode="after")
    def _ranges(self):
        _check_range(self.range_mm, 0, MAX_MM)
        if self.stereo_block_px % 2 == 0:
            raise ValueError(f"stereo_block_px {self.stereo_block_px} must be odd (OpenCV's block matcher)")
        if min(self.axial_sigma_mm) < 0 or max(self.axial_sigma_mm) > 100:
            raise ValueError("axial_sigma_mm coefficients must be in [0, 100] (mm, mm/m, mm/m^2)")
        return self


class OutputCfg(Strict):
    rgb_format: Literal["png", "jpg"] = "png"
    jpg_quality: int = Field(95, ge=1, le=100)
    depth_scale: float = Field(0.1, ge=0.001, le=10, description=(
        "depth PNG value x depth_scale = mm (uint16: 0.001 reaches 65 mm, 10 reaches 655 m)"))


class Recipe(Strict):
    name: str = Field("dataset", max_length=200)
    scenes: int = Field(4, ge=1, le=MAX_IDS, description="scene folders are six-digit ids")
    objects: ObjectsCfg
    room: RoomCfg = RoomCfg()
    lights: LightsCfg = LightsCfg()
    physics: PhysicsCfg = PhysicsCfg()
    cameras: CamerasCfg = CamerasCfg()
    render: RenderCfg = RenderCfg()
    markers: MarkersCfg = MarkersCfg()
    sensor: SensorCfg = SensorCfg()
    output: OutputCfg = OutputCfg()

    @model_validator(mode="after")
    def _feasible(self):
        room = self.room.size_mm
        far = self.cameras.distance_mm[1]
        if far * 2 > min(room[0], room[1]) or far > room[2]:
            raise ValueError(f"cameras.distance_mm high {far} does not fit in room.size_mm {list(room)}")
        dr = self.physics.drop_region_mm
        if 2 * max(dr) > min(room[0], room[1]):
            raise ValueError(f"physics.drop_region_mm {list(dr)} is larger than the room")
        if self.sensor.rgb.model == "realistic" and self.render.denoiser == "optix":
            raise ValueError("sensor.rgb.model: realistic needs the linear light before denoising, which Cycles' "
                             "built-in OptiX denoiser does not give; use render.denoiser: oidn (the same OIDN "
                             "network, run after compositing) or none")
        return self

    def hash(self) -> str:
        return hashlib.sha256(self.model_dump_json().encode()).hexdigest()[:16]


def format_errors(path: str, e: ValidationError, flags: dict[str, str] | None = None) -> str:
    """One line per problem, naming the field (and the command-line flag that set it, from `flags`)."""
    lines = [f"{path}: invalid recipe"]
    for err in e.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        name = f"field '{loc}'" + (f" (set by {flags[loc]})" if flags and loc in flags else "")
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field (check the spelling; see blender_scenes/default.yaml for the fields)"
        val = err.get("input")
        shown = "" if isinstance(val, dict) else f" (got {val!r})"
        lines.append(f"  {name}: {msg}{shown}")
    return "\n".join(lines)


def load_recipe(path: str | Path, overrides: dict | None = None, flags: dict[str, str] | None = None) -> Recipe:
    """Read and validate a recipe; `overrides` (field -> value) are applied on top (CLI options; `flags`
    names the option that set each field, for the messages)."""
    path = Path(path)
    if not path.is_file():
        raise DatagenError(f"{path}: recipe file not found")
    check_size(path, RECIPE_MAX_BYTES, "recipe")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except UnicodeDecodeError:
        raise DatagenError(f"{path}: not a text file; a recipe is YAML (see blender_scenes/default.yaml)") from None
    except yaml.YAMLError as e:
        raise DatagenError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise DatagenError(f"{path}: a recipe must be a mapping of fields")
    for key, val in (overrides or {}).items():  # dotted names reach nested sections: sensor.rgb.model
        *sections, field = key.split(".")
        node = data
        for sec in sections:
            if node.get(sec) is None:
                node[sec] = {}
            node = node[sec]
            if not isinstance(node, dict):
                break  # a section that is no mapping: validation names it below
        else:
            node[field] = val
    base = path.parent
    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as e:
        raise DatagenError(format_errors(str(path), e, flags)) from None
    # relative paths in a recipe are relative to the recipe file
    upd = {}
    if recipe.objects.bop_dataset and not recipe.objects.bop_dataset.is_absolute():
        recipe = recipe.model_copy(update={"objects": recipe.objects.model_copy(
            update={"bop_dataset": (base / recipe.objects.bop_dataset).resolve()})})
    if recipe.objects.models_dir and not recipe.objects.models_dir.is_absolute():
        upd["objects"] = recipe.objects.model_copy(update={"models_dir": (base / recipe.objects.models_dir).resolve()})
    D = recipe.objects.distractors
    if D.models_dir and not D.models_dir.is_absolute():
        o = upd.get("objects", recipe.objects)
        upd["objects"] = o.model_copy(update={"distractors": D.model_copy(
            update={"models_dir": (base / D.models_dir).resolve()})})
    if recipe.room.texture_dir and not recipe.room.texture_dir.is_absolute():
        upd["room"] = recipe.room.model_copy(update={"texture_dir": (base / recipe.room.texture_dir).resolve()})
    if recipe.lights.hdri_dir and not recipe.lights.hdri_dir.is_absolute():
        upd["lights"] = recipe.lights.model_copy(update={"hdri_dir": (base / recipe.lights.hdri_dir).resolve()})
    if recipe.physics.rest_prior and not recipe.physics.rest_prior.is_absolute():
        upd["physics"] = recipe.physics.model_copy(update={"rest_prior": (base / recipe.physics.rest_prior).resolve()})
    if recipe.render.camera_json and not recipe.render.camera_json.is_absolute():
        upd["render"] = recipe.render.model_copy(update={"camera_json": (base / recipe.render.camera_json).resolve()})
    recipe = recipe.model_copy(update=upd) if upd else recipe
    return with_bop_dataset(recipe, str(path)) if recipe.objects.bop_dataset else recipe


def with_bop_dataset(recipe: Recipe, where: str) -> Recipe:
    """The recipe with its BOP dataset's parts filled in: models/ as the library, all of its objects as
    targets (when none are named), its camera.json as the camera (when the recipe sets none). Checked
    here, before anything renders, with the file and field named."""
    from .fileio import read_json
    root = recipe.objects.bop_dataset
    models, camera = root / "models", root / "camera.json"
    info = models / "models_info.json"
    fix = "objects.bop_dataset must be a BOP dataset folder (models/obj_XXXXXX.ply, models/models_info.json, camera.json)"
    if not root.is_dir():
        raise DatagenError(f"{where}: objects.bop_dataset {root}: folder not found; {fix}")
    if not info.is_file():
        raise DatagenError(f"{info}: not found; {fix}")
    o, r = recipe.objects, recipe.render
    if o.models_dir is not None and o.models_dir.resolve() != models.resolve():
        raise DatagenError(f"{where}: objects.models_dir {o.models_dir} and objects.bop_dataset {root} name two "
                           f"libraries; give one of them")
    upd_o: dict = {"models_dir": models.resolve()}
    if not o.targets:
        try:
            ids = sorted(int(k) for k in read_json(info))
        except (ValueError, AttributeError, TypeError) as e:
            raise DatagenError(f"{info}: not a BOP models_info.json (object ids as keys): {e}") from None
        if not ids:
            raise DatagenError(f"{info}: lists no objects; {fix}")
        upd_o["targets"] = [TargetSpec(object=i) for i in ids]
        n = len(ids)
        if n > 50 and o.targets_per_scene is None:
            raise DatagenError(f"{where}: {info} lists {n} objects, more than the 50 a scene holds; set "
                               f"objects.targets_per_scene (e.g. [10, 20])")
        if o.targets_per_scene is not None and o.targets_per_scene[1] > n:
            raise DatagenError(f"{where}: objects.targets_per_scene {list(o.targets_per_scene)} asks for more than "
                               f"the {n} objects of {info}")
    upd_r = {}
    if r.intrinsics is None and r.camera_json is None:
        if not camera.is_file():
            raise DatagenError(f"{camera}: not found; {fix}, or set render.intrinsics")
        upd_r["camera_json"] = camera.resolve()
    return recipe.model_copy(update={"objects": o.model_copy(update=upd_o),
                                     **({"render": r.model_copy(update=upd_r)} if upd_r else {})})
