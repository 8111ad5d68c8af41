"""Scene descriptions: plain records sampled with numpy from a recipe, realised by datagen.render.

Keeping the description apart from Blender means every random choice is made here, seeded and
testable without bpy, and a scene can be written out (scene_world.json) and rebuilt exactly.
Units: millimetres, world frame z up with the floor at z = 0.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from . import appearance
from .geometry import look_at_cv, make_pose
from .objects import ObjectLibrary
from .procedural import primitive_mesh
from .recipe import Recipe
from .rest import prior_rotation, read_rest_prior

SPLITS = {"train_pbr": 0, "test": 1, "val": 2}
PATTERNS = ("noise", "voronoi", "wave", "checker", "brick", "magic")
SUBSYSTEMS = ("objects", "physics", "materials", "lights", "cameras", "markers", "cycles", "sensor", "camera")  # append only


def scene_rngs(seed: int, split: str, scene_id: int) -> dict[str, np.random.Generator]:
    """Independent generators per subsystem, from (recipe seed, split, scene id) alone.

    Any worker count or order therefore renders the same scene from the same recipe.
    """
    root = np.random.SeedSequence(entropy=seed, spawn_key=(SPLITS[split], scene_id))
    return {name: np.random.default_rng(s) for name, s in zip(SUBSYSTEMS, root.spawn(len(SUBSYSTEMS)))}


CYCLES_SEED_MAX = 2**31 - 1  # Blender's int property limit for cycles.seed


def cycles_view_seed(scene_seed: int, im_id: int) -> int:
    """A view's Cycles seed: the scene's plus the view index, wrapped past Blender's limit (seeds within
    it, every one before the wrap was added, are unchanged)."""
    s = scene_seed + im_id
    return s - (CYCLES_SEED_MAX + 1) if s > CYCLES_SEED_MAX else s


def uniform(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


@dataclass
class Material:
    kind: str                       # "pattern", "image", "flat", "texture", "family", "pbr"
    color_a: tuple = (0.5, 0.5, 0.5)
    color_b: tuple = (0.5, 0.5, 0.5)
    pattern: str = "noise"
    scale: float = 5.0
    roughness: float = 0.5
    specular: float = 0.5
    image: str | None = None
    family: str | None = None       # kind "family": appearance.FAMILIES, its parameters in `params`
    params: dict | None = None
    maps: dict | None = None        # kind "pbr": map paths by role (appearance.pbr_maps)


@functools.lru_cache(maxsize=8)
def distractor_library(models_dir: str) -> ObjectLibrary:
    """The library of objects.distractors.models_dir, opened once per process (its meshes cached)."""
    return ObjectLibrary(models_dir)


@dataclass
class ObjectInstance:
    name: str
    role: str                       # "target" | "distractor"
    obj_id: int | None              # library object, or None for a primitive
    primitive: dict | None          # {"kind": ..., "dims": [x, y, z]} for primitives
    material: Material
    drop_pose: list                 # 4x4 world pose (mm) before physics
    friction: float
    linear_damping: float
    angular_damping: float
    pose: list | None = None        # 4x4 world pose (mm) after physics
    in_room: bool = True
    models_dir: str | None = None   # obj_id is of this folder (objects.distractors.models_dir), not the library

    def mesh(self, library: ObjectLibrary):
        if self.obj_id is not None:
            lib = library if self.models_dir is None else distractor_library(self.models_dir)
            return lib.get(self.obj_id).mesh
        return primitive_mesh(self.primitive["kind"], self.primitive["dims"])


CEILING_LIGHT_FRACTION = 0.25  # half-size of the ceiling panel as a fraction of the room's width and depth
CEILING_LIGHT_DROP_MM = 10.0  # the panel hangs this far below the ceiling


@dataclass
class SceneDesc:
    scene_id: int
    split: str
    room_size: tuple
    floor: Material
    walls: Material
    ceiling_strength: float
    ceiling_color: tuple
    point_strength: float
    point_color: tuple
    point_location: tuple
    point_radius: float
    objects: list[ObjectInstance] = field(default_factory=list)
    cycles_seed: int = 0
    style: str = "randomised"
    ceiling_on: bool = True
    point_on: bool = True
    ceiling_temperature: float | None = None  # K; None: ceiling_color is the colour
    point_temperature: float | None = None
    hdri: dict | None = None  # {"path", "rotation_deg", "strength", "mean_up", "suns"}: an open scene

    @property
    def targets(self) -> list[ObjectInstance]:
        return [o for o in self.objects if o.role == "target" and o.in_room]

    def to_json(self) -> dict:
        return asdict(self)

    def lights(self) -> list[dict]:
        return scene_lights(self.to_json())


OPEN_FLOOR = 8.0  # under an HDRI the scene is open: a floor this many times the room's, no walls or ceiling
DISTANT_MM = 1e7  # a distant light (an HDRI's sun) stands in as a sphere this far away


def scene_lights(world: dict) -> list[dict]:
    """The emitters' geometry (world, mm) from a SceneDesc's JSON (scene_world.json): what the renderer
    builds and the twins' influence region casts shadows from. The ceiling panel faces down, into the
    room; the point light is a sphere; an HDRI's bright spots (appearance.hdri_stats) are distant lights,
    given as spheres DISTANT_MM away in their direction, of their angular radius, and `distant: True`."""
    sx, sy, sz = world["room_size"]
    out = []
    if world.get("ceiling_on", True):
        out.append({"kind": "rect", "center": (0.0, 0.0, sz - CEILING_LIGHT_DROP_MM),
                    "half_size": (CEILING_LIGHT_FRACTION * sx, CEILING_LIGHT_FRACTION * sy), "normal": (0.0, 0.0, -1.0)})
    if world.get("point_on", True):
        out.append({"kind": "sphere", "center": tuple(world["point_location"]), "radius": float(world["point_radius"])})
    hdri = world.get("hdri")
    for sun in (hdri or {}).get("suns", []):
        d = appearance.rotate_z(sun["direction"], hdri["rotation_deg"])
        out.append({"kind": "sphere", "center": tuple(DISTANT_MM * d), "distant": True,
                    "radius": float(DISTANT_MM * np.tan(np.radians(min(sun["radius_deg"], 80.0))))})
    return out


def _surface_material(rng, cfg, families=None, textures=None) -> Material:
    """A floor or wall material: randomised patterns, or (`families` given, realistic style) a material
    family; either may instead use `room.texture_dir` (`textures`: its loose images and PBR folders)."""
    images, folders = textures if textures is not None else appearance.room_textures(cfg.texture_dir)
    if families is not None:
        if (images or folders) and rng.random() < cfg.texture_prob:
            k = int(rng.integers(len(images) + len(folders)))
            if k < len(folders):
                return Material(kind="pbr", maps=folders[k], scale=float(rng.uniform(0.5, 2.0)))
            return Material(kind="image", image=images[k - len(folders)], scale=float(rng.uniform(5, 20)),
                            roughness=float(rng.uniform(0.4, 0.9)))
        fam = str(families[int(rng.integers(len(families)))])
        return Material(kind="family", family=fam, params=appearance.sample_family(rng, fam, on_room=True))
    use_image = bool(images) and rng.random() < cfg.texture_prob
    m = Material(kind="image" if use_image else "pattern",
                 color_a=tuple(rng.uniform(0.05, 0.9, 3).round(4)),
                 color_b=tuple(rng.uniform(0.05, 0.9, 3).round(4)),
                 pattern=str(rng.choice(PATTERNS)),
                 scale=uniform(rng, cfg.pattern_scale),
                 roughness=uniform(rng, cfg.roughness))
    if use_image:
        m.image = str(images[int(rng.integers(len(images)))])
    return m


def _sample_light_mix(desc: SceneDesc, rl, L, real: bool) -> None:
    """Which lights a scene has, their colour temperatures and its HDRI, drawn after the draws the
    randomised style always made (so its scenes keep their values)."""
    desc.style = "realistic" if real else "randomised"
    hdri_prob = (0.5 if real else 0.0) if L.hdri_prob is None else L.hdri_prob
    use_temp = L.color == "temperature" or (L.color == "auto" and real)
    if not (use_temp or hdri_prob > 0 or L.ceiling_prob < 1 or L.point_prob < 1):
        return  # today's randomised lights: no further draw
    desc.ceiling_on = bool(rl.random() < L.ceiling_prob)
    desc.point_on = bool(rl.random() < L.point_prob)
    if use_temp:
        desc.ceiling_temperature = round(uniform(rl, L.temperature_k), 1)
        desc.point_temperature = round(uniform(rl, L.temperature_k), 1)
    if rl.random() < hdri_prob:
        files = appearance.hdri_files(L.hdri_dir)
        path = files[int(rl.integers(len(files)))]
        st = appearance.hdri_stats(path)
        desc.hdri = {"path": path, "rotation_deg": round(uniform(rl, L.hdri_rotation_deg), 3),
                     "strength": round(uniform(rl, L.hdri_strength), 4), "mean_up": st["mean_up"], "suns": st["suns"]}
    if not (desc.ceiling_on or desc.point_on or desc.hdri):
        desc.ceiling_on = True


def _random_rotation(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def _upright_rotation(rng) -> np.ndarray:
    """The model's +z up (world +z), turned at random about it."""
    return Rotation.from_euler("z", rng.uniform(0.0, 2 * np.pi)).as_matrix()


def sample_scene(recipe: Recipe, library: ObjectLibrary, scene_id: int, split: str = "train_pbr",
                 seed: int | None = None) -> SceneDesc:
    """Everything random about a scene except camera views and random markers."""
    rngs = scene_rngs(recipe.render.seed if seed is None else seed, split, scene_id)
    ro, rm, rl, rp = rngs["objects"], rngs["materials"], rngs["lights"], rngs["physics"]
    L, room = recipe.lights, recipe.room
    real = room.style == "realistic"
    tex = appearance.room_textures(room.texture_dir)
    desc = SceneDesc(
        scene_id=scene_id, split=split, room_size=tuple(room.size_mm),
        floor=_surface_material(rm, room, room.floor_families if real else None, tex),
        walls=_surface_material(rm, room, room.wall_families if real else None, tex),
        ceiling_strength=uniform(rl, L.ceiling_strength),
        ceiling_color=tuple(uniform(rl, r) for r in L.ceiling_color),
        point_strength=uniform(rl, L.point_strength_w),
        point_color=tuple(uniform(rl, r) for r in L.point_color),
        point_location=(0.0, 0.0, 0.0), point_radius=float(rl.uniform(5, 100)),
        cycles_seed=int(rngs["cycles"].integers(0, CYCLES_SEED_MAX)),
    )
    ang, rad = rl.uniform(0, 2 * np.pi), uniform(rl, L.point_radius_mm)
    desc.point_location = (float(rad * np.cos(ang)), float(rad * np.sin(ang)), uniform(rl, L.point_height_mm))
    _sample_light_mix(desc, rl, L, real)

    entries: list[tuple[str, int | None, dict | None, Material]] = []
    targets = [library.resolve(spec.object) for spec in recipe.objects.targets for _ in range(spec.count)]
    if recipe.objects.targets_per_scene is not None:  # a subset, in the recipe's order
        lo, hi = recipe.objects.targets_per_scene
        keep = ro.choice(len(targets), size=int(ro.integers(lo, hi + 1)), replace=False)
        targets = [targets[i] for i in sorted(keep)]
    for oid in targets:
        entries.append(("target", oid, None, Material(kind="texture", roughness=float(rm.uniform(0.35, 0.8))), None))
    D = recipe.objects.distractors
    n_dis = int(ro.integers(D.count[0], D.count[1] + 1))
    pool: list[tuple[str | None, int]] = [(None, library.resolve(x)) for x in D.library]
    if D.models_dir is not None:  # a second folder's objects, after the library's
        pool += [(str(D.models_dir), oid) for oid in sorted(distractor_library(str(D.models_dir)).info)]
    for _ in range(n_dis):
        if pool and (not D.primitives or ro.random() < 0.5):
            where, oid = pool[int(ro.integers(len(pool)))]
            mat = Material(kind="texture", roughness=float(rm.uniform(0.35, 0.8)))
            if D.retexture > 0 and rm.random() < D.retexture:  # drawn only when asked: old recipes draw as before
                mat = _distractor_material(rm, D, real)
            entries.append(("distractor", oid, None, mat, where))
        elif D.primitives:
            kind = str(ro.choice(D.primitives))
            dims = [uniform(ro, D.size_mm) for _ in range(3)]
            entries.append(("distractor", None, {"kind": kind, "dims": [round(d, 3) for d in dims]},
                            _distractor_material(rm, D, real), None))

    # drop poses: random orientation, bounding spheres kept apart so nothing starts interpenetrating
    P = recipe.physics
    placed: list[tuple[np.ndarray, float]] = []
    counts = {"target": 0, "distractor": 0}
    for role, oid, prim, mat, where in entries:
        lib = library if where is None else distractor_library(where)
        mesh = lib.get(oid).mesh if oid is not None else primitive_mesh(prim["kind"], prim["dims"])
        radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
        upright = role == "target" and P.target_rest != "free"
        rot = None
        if upright:
            rot = _upright_rotation(ro) if P.target_rest == "upright" else \
                prior_rotation(ro, *read_rest_prior(str(P.rest_prior))[oid])
        # upright or prior: the lowest point this far above the floor; free: the bounding sphere's bottom
        z_lo, z_hi = P.upright_drop_mm if upright else P.drop_height_mm
        base = -float((mesh.vertices @ rot.T)[:, 2].min()) if upright else radius
        for attempt in range(1000):
            lift = 50.0 * (attempt // 50)  # stack higher when the column is crowded
            c = np.array([ro.uniform(-0.5, 0.5) * P.drop_region_mm[0], ro.uniform(-0.5, 0.5) * P.drop_region_mm[1],
                          uniform(ro, (z_lo + base, z_hi + base + lift))])
            if all(np.linalg.norm(c - c2) > radius + r2 + 5.0 for c2, r2 in placed):
                break
        placed.append((c, radius))
        name = f"{role}_{counts[role]:02d}"
        counts[role] += 1
        desc.objects.append(ObjectInstance(
            name=name, role=role, obj_id=oid, primitive=prim, material=mat,
            drop_pose=make_pose(rot if upright else _random_rotation(ro), c).tolist(),
            friction=uniform(rp, P.friction), linear_damping=uniform(rp, P.linear_damping),
            angular_damping=uniform(rp, P.angular_damping), models_dir=where))
    return desc


def _distractor_material(rm, D, real: bool) -> Material:
    """A distractor's dress: a material of D.families (realistic style) or a random pattern or flat
    colour (randomised)."""
    if real:
        fam = str(D.families[int(rm.integers(len(D.families)))])
        return Material(kind="family", family=fam, params=appearance.sample_family(rm, fam, on_room=False))
    return Material(kind="pattern" if rm.random() < 0.5 else "flat",
                    color_a=tuple(rm.uniform(0.02, 0.95, 3).round(4)),
                    color_b=tuple(rm.uniform(0.02, 0.95, 3).round(4)),
                    pattern=str(rm.choice(PATTERNS)), scale=float(rm.uniform(5, 40)),
                    roughness=float(rm.uniform(0.1, 0.9)))


def sample_camera(rng: np.random.Generator, cfg, look_at: np.ndarray) -> np.ndarray:
    """World pose (OpenCV convention, mm) of a camera on a sphere around `look_at`."""
    target = np.asarray(look_at, float) + rng.normal(0.0, cfg.lookat_jitter_mm / np.sqrt(3), 3)
    dist = uniform(rng, cfg.distance_mm)
    elev = np.radians(uniform(rng, cfg.elevation_deg))
    azim = rng.uniform(0, 2 * np.pi)
    eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    return look_at_cv(eye, target, inplane_deg=uniform(rng, cfg.inplane_deg))
