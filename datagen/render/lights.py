"""The scene's lights in Blender from its description: the ceiling panel (emissive, facing down), the
point light (a sphere lamp), each in RGB or as a black body of a colour temperature, and the world:
dark, or an HDRI turned about z and scaled so that its upper hemisphere lights like a uniform sky of
radiance `strength` (appearance.hdri_stats); a scene with an HDRI is a wide floor under its sky."""
from __future__ import annotations

import bpy
import numpy as np

from ..scene import SceneDesc

MM = 0.001
DARK_WORLD = (0.02, 0.02, 0.02, 1)


def build_world(sc, desc: SceneDesc) -> None:
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    nt = world.node_tree
    bg = nt.nodes["Background"]
    sc.world = world
    if not desc.hdri:
        bg.inputs["Color"].default_value = DARK_WORLD
        return
    h = desc.hdri
    tc = nt.nodes.new("ShaderNodeTexCoord")
    mp = nt.nodes.new("ShaderNodeMapping")
    mp.vector_type = "POINT"
    mp.inputs["Rotation"].default_value = (0.0, 0.0, float(np.radians(h["rotation_deg"])))
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(h["path"], check_existing=True)
    env.interpolation = "Linear"
    nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    bg.inputs["Strength"].default_value = float(h["strength"] / h["mean_up"])


def build_lights(sc, desc: SceneDesc, pass_index: int) -> None:
    """The ceiling panel and point light the description has (`desc.lights()` gives their geometry)."""
    for light in desc.lights():
        if light.get("distant"):
            continue  # an HDRI's sun: light of the world, not a lamp
        if light["kind"] == "rect":
            _ceiling_panel(sc, desc, light, pass_index)
        else:
            _point(sc, desc, light)


def _ceiling_panel(sc, desc, panel, pass_index) -> None:
    hx, hy = (h * MM for h in panel["half_size"])
    me = bpy.data.meshes.new("ceiling_light")  # wound to face down, into the room
    me.from_pydata([(-hx, -hy, 0), (-hx, hy, 0), (hx, hy, 0), (hx, -hy, 0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("ceiling_light", me)
    ob.location = tuple(np.asarray(panel["center"]) * MM)
    sc.collection.objects.link(ob)
    mat = bpy.data.materials.new("ceiling_light")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    em = nt.nodes.new("ShaderNodeEmission")
    if desc.ceiling_temperature is not None:
        bb = nt.nodes.new("ShaderNodeBlackbody")
        bb.inputs["Temperature"].default_value = desc.ceiling_temperature
        nt.links.new(bb.outputs["Color"], em.inputs["Color"])
    else:
        em.inputs["Color"].default_value = (*desc.ceiling_color, 1)
    em.inputs["Strength"].default_value = desc.ceiling_strength
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(em.outputs["Emission"], out.inputs["Surface"])
    me.materials.append(mat)
    ob.pass_index = pass_index


def _point(sc, desc, point) -> None:
    light = bpy.data.lights.new("point", "POINT")
    light.energy = desc.point_strength
    if desc.point_temperature is not None:
        light.use_temperature = True
        light.temperature = desc.point_temperature
        light.color = (1.0, 1.0, 1.0)
    else:
        light.color = desc.point_color
    light.shadow_soft_size = point["radius"] * MM
    lo = bpy.data.objects.new("point", light)
    lo.location = tuple(np.asarray(point["center"]) * MM)
    sc.collection.objects.link(lo)
