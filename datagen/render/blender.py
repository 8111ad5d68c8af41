"""Blender realisation of a SceneDesc: build, simulate, place markers, render passes.

Callers use the small API of `BlenderScene` and never touch bpy themselves. Blender works in
metres; every value crossing this API is in millimetres (converted here, once).
"""
from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
import OpenEXR
from scipy.spatial.transform import Rotation

from ..errors import DatagenError
from ..fileio import read_image
from ..geometry import Intrinsics, blender_camera_from_K, opencv_cam_world_to_blender
from ..objects import ObjectLibrary
from ..ply import MeshData
from ..scene import OPEN_FLOOR, Material, SceneDesc
from .lights import build_lights, build_world
from .materials import build_family, build_pbr

log = logging.getLogger("datagen.render")
MM = 0.001

# object pass indices: targets 1.., distractors and room well apart, markers from MARKER_BASE
DISTRACTOR_BASE = 500
ROOM_INDEX = 900
MARKER_BASE = 1000


def _to_m(T_mm) -> np.ndarray:
    T = np.array(T_mm, float).copy()
    T[:3, 3] *= MM
    return T


def _to_mm(T_m) -> np.ndarray:
    T = np.array(T_m, float).copy()
    T[:3, 3] /= MM
    return T


def _set_matrix(ob, T_m: np.ndarray) -> None:
    from mathutils import Matrix
    ob.matrix_world = Matrix(T_m.tolist())


def mesh_from_data(name: str, md: MeshData) -> bpy.types.Mesh:
    """A Blender mesh (metres) from model data (mm), with UVs or vertex colours carried over."""
    me = bpy.data.meshes.new(name)
    v = (np.asarray(md.vertices, float) * MM).astype(np.float32)
    f = np.asarray(md.faces, np.int32)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    me.polygons.foreach_set("use_smooth", np.ones(len(f), dtype=bool))
    if md.uv is not None:
        uvl = me.uv_layers.new(name="UVMap")
        uvl.uv.foreach_set("vector", np.asarray(md.uv, np.float32)[f.ravel()].ravel())
    if md.colors is not None:
        ca = me.color_attributes.new(name="Col", type="BYTE_COLOR", domain="POINT")
        rgba = np.concatenate([np.asarray(md.colors, np.float32) / 255.0, np.ones((len(v), 1), np.float32)], 1)
        ca.data.foreach_set("color_srgb", rgba.ravel())
    me.update()
    me.validate(clean_customdata=False)
    return me


def _quad_uv(q) -> np.ndarray:
    """UV of a room quad's corners: metres along its first edge (u) and across it (v)."""
    q = np.asarray(q, float)
    e_u = q[1] - q[0]
    e_u /= np.linalg.norm(e_u)
    e_n = np.cross(q[1] - q[0], q[3] - q[0])
    e_v = np.cross(e_n / np.linalg.norm(e_n), e_u)
    return np.stack([(q - q[0]) @ e_u, (q - q[0]) @ e_v], 1).astype(np.float32)


def _repeatable_output(sc) -> None:
    """No dither and no date/time/render-time stamps: same scene, same bytes."""
    sc.render.dither_intensity = 0.0
    for attr in dir(sc.render):
        if attr.startswith("use_stamp"):
            setattr(sc.render, attr, False)


def _png_output(sc) -> None:
    s = sc.render.image_settings
    s.media_type = "IMAGE"
    s.file_format, s.color_depth, s.compression, s.color_mode = "PNG", "8", 0, "RGB"


def _exr_channels(path: Path, suffixes: list[str]) -> dict[str, np.ndarray]:
    """The channels of an EXR whose names end with `suffixes`, by suffix; a missing one is an error."""
    out = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                for suf in suffixes:
                    if name.endswith(suf):
                        out[suf] = np.array(ch.pixels)
    missing = [x for x in suffixes if x not in out]
    if missing:
        raise DatagenError(f"{path}: Blender wrote no {', '.join(missing)} channel(s)")
    return out


# Render-layer passes as the compositor names them, with the File Output item type that keeps them float
# and the channels that single-layer EXR writes for that type.
_PASS_ITEMS = {"Image": ("RGBA", "RGB"), "Denoising Albedo": ("RGBA", "RGB"), "Denoising Normal": ("VECTOR", "XYZ"),
               "Depth": ("FLOAT", "R"), "Object Index": ("FLOAT", "R")}


class BlenderScene:
    """One scene in Blender. Rebuilt from factory settings per scene so nothing leaks between scenes."""

    def __init__(self, library: ObjectLibrary, intr: Intrinsics, threads: int = 0, device=None):
        self.library = library
        self.intr = intr
        self.threads = threads
        self.device = device  # devices.Device; None: the CPU
        self.objects: dict[str, bpy.types.Object] = {}
        self.markers: dict[str, list[bpy.types.Object]] = {}
        self.pass_index: dict[str, int] = {}
        self.focus: tuple[float, float] | None = None  # (focus mm, f-number) of the beauty renders
        self._tmp = Path(tempfile.mkdtemp(prefix="datagen_render_"))

    # ------------------------------------------------------------------ build

    def build(self, desc: SceneDesc) -> None:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.objects.clear()
        self.markers.clear()
        self.pass_index.clear()
        sc = bpy.context.scene
        self.sc = sc
        sc.unit_settings.system = "METRIC"
        sc.render.engine = "CYCLES"
        if self.device is not None:
            self.device.apply(sc)
        else:
            sc.cycles.device = "CPU"
        if self.threads:
            sc.render.threads_mode = "FIXED"
            sc.render.threads = self.threads
        sc.render.resolution_x, sc.render.resolution_y = self.intr.width, self.intr.height
        sc.render.resolution_percentage = 100
        _repeatable_output(sc)
        # realistic: AgX, a film-like tone curve (highlights roll off, as a camera's do); randomised: Standard
        sc.view_settings.view_transform = "AgX" if desc.style == "realistic" else "Standard"
        sc.view_settings.look = "None"
        sc.cycles.use_animated_seed = False
        build_world(sc, desc)
        vl = sc.view_layers[0]
        vl.use_pass_z = True
        vl.use_pass_object_index = True
        self._build_room(desc)
        build_lights(sc, desc, ROOM_INDEX)
        for k, inst in enumerate(desc.objects):
            md = inst.mesh(self.library)
            ob = bpy.data.objects.new(inst.name, mesh_from_data(inst.name, md))
            sc.collection.objects.link(ob)
            ob.data.materials.append(self._material(inst.name, inst.material, md))
            _set_matrix(ob, _to_m(inst.drop_pose))
            idx = (1 + sum(1 for o in desc.objects[:k] if o.role == "target")) if inst.role == "target" \
                else DISTRACTOR_BASE + k
            ob.pass_index = idx
            self.pass_index[inst.name] = idx
            self.objects[inst.name] = ob
        self._build_camera()

    def _build_room(self, desc: SceneDesc) -> None:
        """Floor, walls and ceiling, each quad with a UV of its in-plane metres (u horizontal, v up the
        wall): the families' planks and tiles and the PBR maps lie on it. Under an HDRI the room is open:
        a floor OPEN_FLOOR times wider and no walls or ceiling, so the map's sky, sun and lamps light the
        scene unblocked and its surroundings are the background (the physics walls stay)."""
        sx, sy, sz = (s * MM for s in desc.room_size)
        hx, hy = sx / 2, sy / 2
        fx, fy = (hx * OPEN_FLOOR, hy * OPEN_FLOOR) if desc.hdri else (hx, hy)
        floor = [(-fx, -fy, 0), (fx, -fy, 0), (fx, fy, 0), (-fx, fy, 0)]
        walls = [
            [(-hx, -hy, 0), (-hx, hy, 0), (-hx, hy, sz), (-hx, -hy, sz)],
            [(hx, hy, 0), (hx, -hy, 0), (hx, -hy, sz), (hx, hy, sz)],
            [(hx, -hy, 0), (-hx, -hy, 0), (-hx, -hy, sz), (hx, -hy, sz)],
            [(-hx, hy, 0), (hx, hy, 0), (hx, hy, sz), (-hx, hy, sz)],
        ]
        walls.append([(-hx, hy, sz), (hx, hy, sz), (hx, -hy, sz), (-hx, -hy, sz)])  # ceiling, facing down
        surfaces = [("floor", [floor], desc.floor)] + ([] if desc.hdri else [("walls", walls, desc.walls)])
        for name, quads, mat in surfaces:
            verts = [p for q in quads for p in q]
            faces = [tuple(range(4 * i, 4 * i + 4)) for i in range(len(quads))]
            me = bpy.data.meshes.new(name)
            me.from_pydata(verts, [], faces)
            uvl = me.uv_layers.new(name="UVMap")
            uvl.uv.foreach_set("vector", np.concatenate([_quad_uv(q) for q in quads]).ravel())
            me.update()
            ob = bpy.data.objects.new(name, me)
            self.sc.collection.objects.link(ob)
            ob.data.materials.append(self._material(name, mat, None))
            ob.pass_index = ROOM_INDEX
            self.objects[name] = ob
        # the floor and walls also exist as thick passive boxes for physics (planes tunnel)
        self._room_colliders = (hx, hy, sz)

    def _material(self, name: str, m: Material, md: MeshData | None) -> bpy.types.Material:
        mat = bpy.data.materials.new(name)
        mat.use_nodes = True
        nt = mat.node_tree
        bsdf = nt.nodes["Principled BSDF"]
        bsdf.inputs["Roughness"].default_value = m.roughness
        bsdf.inputs["Specular IOR Level"].default_value = m.specular
        base = bsdf.inputs["Base Color"]
        if m.kind == "family":
            build_family(mat, m)
        elif m.kind == "pbr":
            build_pbr(mat, m)
        elif m.kind == "texture" and md is not None and md.uv is not None and md.texture is not None:
            tex = nt.nodes.new("ShaderNodeTexImage")
            tex.image = bpy.data.images.load(str(md.texture), check_existing=True)
            tex.interpolation = "Linear"
            nt.links.new(tex.outputs["Color"], base)
        elif m.kind == "texture" and md is not None and md.colors is not None:
            attr = nt.nodes.new("ShaderNodeVertexColor")
            attr.layer_name = "Col"
            nt.links.new(attr.outputs["Color"], base)
        elif m.kind in ("pattern", "image"):
            coord = nt.nodes.new("ShaderNodeTexCoord")
            mapping = nt.nodes.new("ShaderNodeMapping")
            nt.links.new(coord.outputs["Object"], mapping.inputs["Vector"])
            mapping.inputs["Scale"].default_value = (m.scale,) * 3
            if m.kind == "image" and m.image:
                tex = nt.nodes.new("ShaderNodeTexImage")
                tex.image = bpy.data.images.load(m.image, check_existing=True)
                tex.projection = "BOX"
                tex.projection_blend = 0.2
                mapping.inputs["Scale"].default_value = (m.scale / 10.0,) * 3
                nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
                nt.links.new(tex.outputs["Color"], base)
            else:
                node_type = {"noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi",
                             "wave": "ShaderNodeTexWave", "checker": "ShaderNodeTexChecker",
                             "brick": "ShaderNodeTexBrick", "magic": "ShaderNodeTexMagic"}[m.pattern]
                tex = nt.nodes.new(node_type)
                if "Scale" in tex.inputs:  # the node's own scale multiplies ours; keep ours the only one
                    tex.inputs["Scale"].default_value = 1.0
                nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
                fac = tex.outputs["Distance"] if m.pattern == "voronoi" else tex.outputs["Fac"]
                ramp = nt.nodes.new("ShaderNodeValToRGB")
                ramp.color_ramp.elements[0].color = (*m.color_a, 1)
                ramp.color_ramp.elements[1].color = (*m.color_b, 1)
                nt.links.new(fac, ramp.inputs["Fac"])
                nt.links.new(ramp.outputs["Color"], base)
        else:
            base.default_value = (*m.color_a, 1)
        return mat

    def _build_camera(self) -> None:
        cam = bpy.data.cameras.new("camera")
        p = blender_camera_from_K(self.intr)
        cam.sensor_fit = "HORIZONTAL"
        cam.sensor_width = p.sensor_width_mm
        cam.lens = p.lens_mm
        cam.shift_x, cam.shift_y = p.shift_x, p.shift_y
        cam.clip_start, cam.clip_end = 0.005, 100.0
        self.sc.render.pixel_aspect_x, self.sc.render.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
        ob = bpy.data.objects.new("camera", cam)
        self.sc.collection.objects.link(ob)
        self.sc.camera = ob
        self.camera = ob

    # ------------------------------------------------------------------ physics

    def simulate(self, desc: SceneDesc, cfg) -> dict:
        """Drop every object and simulate until all are at rest (absolute motion) or time runs out.

        Returns physics info; settled world poses are written into `desc.objects[*].pose` (mm).
        """
        sc = self.sc
        hx, hy, sz = self._room_colliders
        colliders = []
        for name, (size, loc) in {
            "col_floor": ((2 * hx, 2 * hy, 1.0), (0, 0, -0.5)),
            "col_wx0": ((1.0, 2 * hy, sz), (-hx - 0.5, 0, sz / 2)), "col_wx1": ((1.0, 2 * hy, sz), (hx + 0.5, 0, sz / 2)),
            "col_wy0": ((2 * hx, 1.0, sz), (0, -hy - 0.5, sz / 2)), "col_wy1": ((2 * hx, 1.0, sz), (0, hy + 0.5, sz / 2)),
        }.items():
            me = bpy.data.meshes.new(name)
            sx, sy, szz = (s / 2 for s in size)
            me.from_pydata([(x * sx, y * sy, z * szz) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], [],
                           [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
            ob = bpy.data.objects.new(name, me)
            ob.location = loc
            ob.hide_render = True
            sc.collection.objects.link(ob)
            colliders.append(ob)
        bpy.ops.rigidbody.world_add()
        world = sc.rigidbody_world
        world.substeps_per_frame = cfg.substeps
        world.solver_iterations = 20
        n_frames = int(np.ceil(cfg.max_time_s * cfg.fps)) + 1
        world.point_cache.frame_start = 1
        world.point_cache.frame_end = n_frames + 1
        sc.frame_start, sc.frame_end = 1, n_frames + 1
        sc.render.fps = cfg.fps
        sc.render.fps_base = 1.0

        def add_body(ob, kind, shape, friction=0.5, lin=0.1, ang=0.1, mass=1.0):
            for o in bpy.context.view_layer.objects:
                o.select_set(False)
            bpy.context.view_layer.objects.active = ob
            ob.select_set(True)
            bpy.ops.rigidbody.object_add(type=kind)
            rb = ob.rigid_body
            rb.collision_shape = shape
            rb.use_margin = True
            rb.collision_margin = 0.0005
            rb.friction = friction
            rb.restitution = 0.1
            if kind == "ACTIVE":
                rb.mass = mass
                # Bullet puts a body to sleep once it stays this slow for 2 s: ends residual jitter
                rb.use_deactivation = True
                rb.use_start_deactivated = False
                rb.deactivate_linear_velocity = cfg.sleep_linear_mm_s * MM
                rb.deactivate_angular_velocity = np.radians(cfg.sleep_angular_deg_s)

        for ob in colliders:
            add_body(ob, "PASSIVE", "BOX", friction=0.8)
        active = []
        for inst in desc.objects:
            ob = self.objects[inst.name]
            tm = inst.mesh(self.library).trimesh()
            vol = abs(tm.convex_hull.volume) * 1e-9  # m^3
            add_body(ob, "ACTIVE", "CONVEX_HULL", inst.friction, inst.linear_damping, inst.angular_damping,
                     mass=max(0.02, 600.0 * vol))
            active.append((inst, ob))

        prev = None
        at_rest_run = 0
        lin_thr = cfg.settle_linear_mm_s / cfg.fps * MM
        ang_thr = np.radians(cfg.settle_angular_deg_s / cfg.fps)
        settled, frame = False, 1
        max_lin = max_ang = float("nan")
        # Bullet has no rolling friction: cans and spheres would roll for ever. Once every object
        # has had time to land, strong damping stops the rolling. It is set here, between steps,
        # not keyframed: animated rigid-body settings race the simulation in the depsgraph.
        f_damp = max(2, int(round(cfg.settle_after_s * cfg.fps)))
        for frame in range(1, n_frames + 1):
            if frame == f_damp:
                for _, ob in active:
                    ob.rigid_body.linear_damping = ob.rigid_body.angular_damping = cfg.settle_damping
            sc.frame_set(frame)
            M = np.array([np.array(ob.matrix_world) for _, ob in active], dtype=np.float64)
            if prev is not None:
                dpos = np.linalg.norm(M[:, :3, 3] - prev[:, :3, 3], axis=1)
                # the angle from the rotation vector: arccos of the trace is too coarse in float32
                rel = np.einsum("nji,njk->nik", prev[:, :3, :3], M[:, :3, :3])
                dang = Rotation.from_matrix(rel).magnitude()
                self.last_motion = {inst.name: (float(a), float(b)) for (inst, _), a, b in zip(active, dpos, dang)}
                max_lin, max_ang = float(dpos.max()), float(dang.max())
                at_rest_run = at_rest_run + 1 if (max_lin < lin_thr and max_ang < ang_thr) else 0
                if at_rest_run >= cfg.settle_frames and frame / cfg.fps >= cfg.min_time_s:
                    settled = True
                    break
            prev = M
        poses = {inst.name: np.array(ob.matrix_world) for inst, ob in active}
        bpy.ops.rigidbody.world_remove()
        for ob in colliders:
            bpy.data.objects.remove(ob, do_unlink=True)
        hx_mm, hy_mm = hx / MM, hy / MM
        for inst, ob in active:
            T = poses[inst.name]
            _set_matrix(ob, T)
            inst.pose = _to_mm(T).tolist()
            x, y, z = inst.pose[0][3], inst.pose[1][3], inst.pose[2][3]
            if abs(x) > hx_mm or abs(y) > hy_mm or z < -10.0:
                inst.in_room = False
                ob.hide_render = True
                log.info("scene %d: %s left the room (at %.0f, %.0f, %.0f mm); dropped from the labels",
                         desc.scene_id, inst.name, x, y, z)
        return {"settled": settled, "frames": frame, "time_s": frame / cfg.fps,
                "final_linear_speed_mm_s": max_lin / MM * cfg.fps,
                "final_angular_speed_deg_s": float(np.degrees(max_ang) * cfg.fps)}

    # ------------------------------------------------------------------ markers

    def set_markers(self, variant: str, markers: list[dict], material, indirect: bool = False,
                    bounce_shadows: bool = False) -> None:
        """Create the marker spheres of a variant (hidden until shown). Each dict: host, center_model, radius.
        Without `indirect` only camera and shadow rays see them, and without `bounce_shadows` only the
        shadow rays of the camera's hits (recipe markers.indirect, markers.bounce_shadows)."""
        for ob in self.markers.pop(variant, []):
            bpy.data.objects.remove(ob, do_unlink=True)
        obs = []
        for i, m in enumerate(markers):
            host = self.objects[m["host"]]
            me = self._sphere_mesh(m["radius"])
            ob = bpy.data.objects.new(f"marker_{variant}_{i}", me)
            self.sc.collection.objects.link(ob)
            ob.data.materials.append(self._marker_material(material[i], indirect or bounce_shadows))
            c = np.array(host.matrix_world) @ np.append(np.asarray(m["center_model"]) * MM, 1.0)
            ob.location = tuple(c[:3])
            ob.pass_index = MARKER_BASE + i
            ob.visible_diffuse = ob.visible_glossy = ob.visible_transmission = indirect
            ob.hide_render = True
            obs.append(ob)
        self.markers[variant] = obs

    def _sphere_mesh(self, radius_mm: float):
        key = f"marker_sphere_{radius_mm:.4f}"
        if key in bpy.data.meshes:
            return bpy.data.meshes[key]
        import trimesh
        tm = trimesh.creation.icosphere(subdivisions=4, radius=radius_mm)
        return mesh_from_data(key, MeshData(np.asarray(tm.vertices), np.asarray(tm.faces)))

    def _marker_material(self, p: dict, every_shadow: bool = True):
        """The marker's Principled BSDF. Without `every_shadow` it is also transparent to shadow rays cast
        from a path's later vertices (Light Path: a shadow ray of depth 2 or more; Cycles counts a
        shadow ray one bounce past its vertex, so the camera's hits cast depth 1): a marker shadows what
        the camera sees, not the surfaces whose bounced light reaches other pixels, whose single paths
        would land anywhere in the frame and leave no region exact (docs/render.md, twins)."""
        key = f"marker_{p['grey']:.4f}_{p['roughness']:.4f}_{p['specular']:.4f}_{'all' if every_shadow else 'cam'}"
        if key in bpy.data.materials:
            return bpy.data.materials[key]
        mat = bpy.data.materials.new(key)
        mat.use_nodes = True
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        bsdf = nodes["Principled BSDF"]
        g = p["grey"]
        bsdf.inputs["Base Color"].default_value = (g, g, g, 1)
        bsdf.inputs["Roughness"].default_value = p["roughness"]
        bsdf.inputs["Specular IOR Level"].default_value = p["specular"]
        bsdf.inputs["Coat Weight"].default_value = 0.3
        if not every_shadow:
            path = nodes.new("ShaderNodeLightPath")
            later = nodes.new("ShaderNodeMath")
            later.operation = "GREATER_THAN"
            later.inputs[1].default_value = 1.5
            links.new(path.outputs["Ray Depth"], later.inputs[0])
            both = nodes.new("ShaderNodeMath")
            both.operation = "MULTIPLY"
            links.new(path.outputs["Is Shadow Ray"], both.inputs[0])
            links.new(later.outputs["Value"], both.inputs[1])
            mix = nodes.new("ShaderNodeMixShader")
            links.new(both.outputs["Value"], mix.inputs["Fac"])
            links.new(bsdf.outputs["BSDF"], mix.inputs[1])
            links.new(nodes.new("ShaderNodeBsdfTransparent").outputs["BSDF"], mix.inputs[2])
            links.new(mix.outputs["Shader"], nodes["Material Output"].inputs["Surface"])
        return mat

    def show_markers(self, variant: str | None) -> None:
        for v, obs in self.markers.items():
            for ob in obs:
                ob.hide_render = v != variant

    # ------------------------------------------------------------------ rendering

    def set_camera(self, T_world_cam_cv_mm: np.ndarray) -> None:
        _set_matrix(self.camera, _to_m(opencv_cam_world_to_blender(np.asarray(T_world_cam_cv_mm, float))))

    def set_focus(self, focus_mm: float | None, fstop: float | None = None) -> None:
        """Depth of field for the beauty renders (a thin lens at the intrinsics' focal length, focused
        `focus_mm` along the optical axis at `fstop`); None: a pinhole. Label renders stay pinhole."""
        self.focus = None if focus_mm is None else (float(focus_mm), float(fstop))

    @property
    def lens_mm(self) -> float:
        return float(self.camera.data.lens)

    def render_beauty(self, cfg, seed: int, region: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, float]:
        """Path-traced RGB (uint8, H x W x 3) and the render seconds.

        `region` (x0, y0, x1, y1, pixels, end exclusive) renders only that box (Cycles render border,
        full frame kept); pixels outside it are undefined and must come from elsewhere.
        """
        self._setup_beauty(cfg, seed, region, denoise=cfg.denoiser != "none")
        _png_output(self.sc)
        raw = self._tmp / f"beauty_{os.getpid()}.png"
        self.sc.render.filepath = str(raw)
        t0 = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        dt = time.perf_counter() - t0
        self.sc.render.use_border = False
        return read_image(raw), dt

    def render_passes(self, cfg, seed: int, region: tuple[int, int, int, int] | None = None,
                      guides: bool = True) -> tuple[dict[str, np.ndarray], float]:
        """The noisy beauty as the denoiser takes it: linear RGB, albedo and normal guides (float32,
        H x W x 3 each, top row first) and the render seconds. Twins composited from these in their
        borders and denoised afterwards (`denoise`) agree with denoised full twins; a frame denoised
        inside its border does not (OIDN sees only the border). `guides=False`: the linear RGB alone
        (what a camera model takes)."""
        self._setup_beauty(cfg, seed, region, denoise=False)
        vl = self.sc.view_layers[0]
        vl.cycles.denoising_store_passes = guides
        try:
            got, dt = self._render_float_passes("passes", ["Image", "Denoising Albedo", "Denoising Normal"] if guides
                                                else ["Image"])
        finally:
            vl.cycles.denoising_store_passes = False
            self.sc.render.use_border = False
        names = {"rgb": "Image", "albedo": "Denoising Albedo", "normal": "Denoising Normal"}
        return {k: got[n] for k, n in names.items() if n in got}, dt

    def denoise(self, passes: dict[str, np.ndarray], linear: bool = False,
                prefilter: str = "accurate") -> tuple[np.ndarray, float]:
        """OpenImageDenoise on full-frame passes (the compositor's Denoise node: albedo and normal
        guides, prefiltered as `prefilter` says (render.denoise_prefilter), high quality, HDR), then the scene's view transform to uint8 RGB,
        as `render_beauty` writes it (`linear`: the denoised linear RGB, float32, for a camera model).
        Returns the image and the seconds."""
        return self._composite("denoise", passes, linear, prefilter)

    def tone_map(self, linear: np.ndarray) -> tuple[np.ndarray, float]:
        """Linear RGB (H x W x 3 float) through the scene's view transform (AgX or Standard) to uint8
        RGB, exactly as Cycles' own output is: the camera model's noise goes in before the tone curve."""
        return self._composite("tonemap", {"rgb": linear}, False)

    def _composite(self, kind: str, passes: dict[str, np.ndarray], linear: bool,
                   prefilter: str = "accurate") -> tuple[np.ndarray, float]:
        """Run a compositor-only scene (`denoise`: the Denoise node; `tonemap`: nothing) on float images."""
        sc, W, H = self.sc, self.intr.width, self.intr.height
        name = f"datagen_{kind}"
        keys = ("rgb", "albedo", "normal") if kind == "denoise" else ("rgb",)
        ds = bpy.data.scenes.get(name)
        if ds is None:  # a scene with no render layers: rendering it only runs its compositor
            ds = bpy.data.scenes.new(name)
            ds.render.resolution_x, ds.render.resolution_y, ds.render.resolution_percentage = W, H, 100
            _repeatable_output(ds)
            ds.view_settings.view_transform = sc.view_settings.view_transform
            ds.view_settings.look = sc.view_settings.look
            ds.render.compositor_denoise_final_quality = "HIGH"
            tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
            ds.compositing_node_group = tree
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
            out = tree.nodes.new("NodeGroupOutput")
            node = None
            if kind == "denoise":
                node = tree.nodes.new("CompositorNodeDenoise")
                node.inputs["Prefilter"].default_value = "Accurate"
                node.inputs["HDR"].default_value = True
                tree.links.new(node.outputs["Image"], out.inputs[0])
            for key, sock in zip(keys, ("Image", "Albedo", "Normal")):
                im = bpy.data.images.new(f"{name}_{key}", W, H, alpha=True, float_buffer=True)
                im.colorspace_settings.name = "Non-Color" if key == "normal" else "Linear Rec.709"
                n = tree.nodes.new("CompositorNodeImage")
                n.image = im
                tree.links.new(n.outputs["Image"], node.inputs[sock] if node is not None else out.inputs[0])
        ds.view_settings.view_transform = sc.view_settings.view_transform  # the room style may change it
        if kind == "denoise":
            next(n for n in ds.compositing_node_group.nodes if n.bl_idname == "CompositorNodeDenoise").inputs[
                "Prefilter"].default_value = prefilter.capitalize()
        gpu = self.device is not None and self.device.type != "CPU"
        ds.render.compositor_device = "CPU"  # the GPU compositor needs a GPU context headless bpy may lack
        ds.render.compositor_denoise_device = "AUTO" if gpu else "CPU"  # OIDN itself on the rendering GPU
        t0 = time.perf_counter()
        for key in keys:
            im = bpy.data.images[f"{name}_{key}"]
            rgba = np.ones((H, W, 4), np.float32)
            rgba[..., :3] = passes[key]
            im.pixels.foreach_set(rgba[::-1].ravel())  # Blender's rows run bottom up
            im.pack()  # the compositor reads the packed buffer, not the unsaved pixels
        if linear:
            s = ds.render.image_settings
            s.media_type = "IMAGE"
            s.file_format, s.color_depth, s.exr_codec, s.color_mode = "OPEN_EXR", "32", "ZIP", "RGB"
            raw = self._tmp / f"{kind}_{os.getpid()}.exr"
        else:
            _png_output(ds)
            raw = self._tmp / f"{kind}_{os.getpid()}.png"
        ds.render.filepath = str(raw)
        bpy.ops.render.render(write_still=True, scene=ds.name)
        if linear:
            ch = _exr_channels(raw, ["R", "G", "B"])
            return np.stack([ch["R"], ch["G"], ch["B"]], -1).astype(np.float32), time.perf_counter() - t0
        return read_image(raw), time.perf_counter() - t0

    def _setup_beauty(self, cfg, seed: int, region, denoise: bool) -> None:
        sc = self.sc
        W, H = self.intr.width, self.intr.height
        sc.render.use_border = region is not None
        sc.render.use_crop_to_border = False
        if region is not None:  # one pixel more on each side: Blender rounds the border inwards
            x0, y0, x1, y1 = max(0, region[0] - 1), max(0, region[1] - 1), min(W, region[2] + 1), min(H, region[3] + 1)
            sc.render.border_min_x, sc.render.border_max_x = x0 / W, x1 / W
            sc.render.border_min_y, sc.render.border_max_y = 1.0 - y1 / H, 1.0 - y0 / H  # Blender: y up
        c = sc.cycles
        c.samples = cfg.samples
        c.use_adaptive_sampling = cfg.adaptive_threshold > 0
        if cfg.adaptive_threshold > 0:
            c.adaptive_threshold = cfg.adaptive_threshold
        c.use_denoising = denoise
        if c.use_denoising:  # guided by albedo and normal, prefiltered: the settings OIDN is trained for
            c.denoiser = "OPTIX" if cfg.denoiser == "optix" else "OPENIMAGEDENOISE"
            c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            c.denoising_prefilter = cfg.denoise_prefilter.upper()
            c.denoising_quality = "HIGH"
            c.denoising_use_gpu = self.device is not None and self.device.type != "CPU"
        c.max_bounces = cfg.max_bounces
        c.diffuse_bounces = c.glossy_bounces = min(cfg.max_bounces, 3)
        c.transmission_bounces = c.transparent_max_bounces = cfg.max_bounces
        c.volume_bounces = 0
        c.caustics_reflective = c.caustics_refractive = False
        c.use_light_tree = cfg.light_tree
        c.filter_width = 1.5
        c.seed = seed
        dof = self.camera.data.dof
        dof.use_dof = self.focus is not None
        if dof.use_dof:
            dof.focus_distance, dof.aperture_fstop = self.focus[0] * MM, self.focus[1]

    def _render_float_passes(self, kind: str, passes: list[str]) -> tuple[dict[str, np.ndarray], float]:
        """Render the scene once and return its render-layer `passes` as float32 arrays (H x W x 3 for
        colours and vectors, H x W for values, top row first) and the render seconds.

        Each pass goes to a single-part EXR of its own through the compositor's File Output node:
        bpy 5.0's multilayer EXR writer refuses any file of several parts when the pixels are not
        square ('Conflicting attributes ... pixelAspectRatio'), and every real camera has fx != fy.
        The values are those of the multilayer file, bit for bit."""
        sc = self.sc
        tree = bpy.data.node_groups.new(f"datagen_{kind}", "CompositorNodeTree")
        rl = tree.nodes.new("CompositorNodeRLayers")
        fo = tree.nodes.new("CompositorNodeOutputFile")
        stem = f"{kind}_{os.getpid()}_"
        fo.directory, fo.file_name = str(self._tmp), stem
        f = fo.format
        f.media_type, f.file_format, f.color_depth, f.exr_codec = "IMAGE", "OPEN_EXR", "32", "ZIP"
        fo.file_output_items.clear()
        paths = {}
        for name in passes:
            fo.file_output_items.new(_PASS_ITEMS[name][0], name)
            tree.links.new(rl.outputs[name], fo.inputs[name])
            paths[name] = self._tmp / f"{stem}{name}.exr"
            paths[name].unlink(missing_ok=True)
        sc.compositing_node_group = tree
        t0 = time.perf_counter()
        try:
            bpy.ops.render.render(write_still=False)
        finally:
            sc.compositing_node_group = None
            bpy.data.node_groups.remove(tree)
        dt = time.perf_counter() - t0
        out = {}
        for name, path in paths.items():
            comps = _PASS_ITEMS[name][1]
            ch = _exr_channels(path, list(comps))
            out[name] = np.stack([ch[c] for c in comps], -1).astype(np.float32) if len(comps) > 1 else ch[comps]
            path.unlink()
        return out, dt

    def render_labels(self, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
        """Exact per-pixel Z depth (mm, 0 = none) and object pass index at pixel centres.

        One sample with a tiny pixel filter puts the sample at the pixel centre, so masks and
        depth are those of the ray through the centre (not anti-aliased, not jittered).
        """
        sc = self.sc
        c = sc.cycles
        c.samples = 1
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.max_bounces = 0
        c.filter_width = 0.01
        c.seed = seed
        self.camera.data.dof.use_dof = False  # depth and masks of the ray through each pixel centre
        got, dt = self._render_float_passes("labels", ["Depth", "Object Index"])
        depth = got["Depth"].astype(np.float64)
        index = np.rint(got["Object Index"]).astype(np.int32)
        depth = depth / MM
        depth[~np.isfinite(depth) | (depth > 1e8)] = 0.0
        return depth, index, dt

    def render_silhouettes(self, names: list[str], seed: int = 0) -> tuple[dict[str, np.ndarray], float]:
        """Full silhouettes ignoring occlusion: each listed object rendered with everything else hidden."""
        saved = {ob.name: ob.visible_camera for ob in self.sc.objects}
        out, total = {}, 0.0
        try:
            for ob in self.sc.objects:
                ob.visible_camera = False
            for group in names:
                group = group if isinstance(group, (list, tuple)) else [group]
                for n in group:
                    self.objects[n].visible_camera = True
                _, index, dt = self.render_labels(seed)
                total += dt
                for n in group:
                    out[n] = index == self.pass_index[n]
                    self.objects[n].visible_camera = False
        finally:
            for ob in self.sc.objects:
                ob.visible_camera = saved[ob.name]
        return out, total

    def close(self) -> None:
        for p in self._tmp.glob("*"):
            p.unlink(missing_ok=True)
        try:
            self._tmp.rmdir()
        except OSError:
            pass
