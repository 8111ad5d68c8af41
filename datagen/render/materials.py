"""Physically based procedural material families as Blender shader nodes, from the parameters that
`datagen.appearance.sample_family` draws (sizes in metres, colours linear), and a user's PBR texture
folders as full PBR materials. One small function per family: it returns the base colour, roughness
and height sockets, and `build_family` wires them into a Principled BSDF with a Bump node.

Patterns use Object coordinates (metres) for 3D textures, and UV (in-plane metres, set on the room's
planes) for 2D layouts: planks and tiles. A random `offset` moves every pattern, so two surfaces of a
family never repeat each other.
"""
from __future__ import annotations

import bpy

from ..scene import Material


def _node(nt, kind: str, **inputs):
    n = nt.nodes.new(kind)
    for k, v in inputs.items():
        if k in n.inputs:
            n.inputs[k].default_value = v
        else:
            setattr(n, k, v)
    return n


def _ramp(nt, fac, a, b, lo=0.0, hi=1.0):
    """Colour between `a` and `b` along a texture factor (`lo`..`hi` of it spans the ramp)."""
    r = nt.nodes.new("ShaderNodeValToRGB")
    r.color_ramp.elements[0].position, r.color_ramp.elements[1].position = lo, hi
    r.color_ramp.elements[0].color = (*a, 1)
    r.color_ramp.elements[1].color = (*b, 1)
    nt.links.new(fac, r.inputs["Fac"])
    return r.outputs["Color"]


def _range(nt, fac, lo, hi):
    """A factor in 0..1 mapped to lo..hi (roughness variation)."""
    m = _node(nt, "ShaderNodeMapRange", **{"From Min": 0.0, "From Max": 1.0, "To Min": lo, "To Max": hi})
    nt.links.new(fac, m.inputs["Value"])
    return m.outputs["Result"]


def _sock(nt, target, v):
    """A node input set to a number, a colour (RGB tuple) or linked to another node's output."""
    if isinstance(v, (int, float)):
        target.default_value = v
    elif isinstance(v, tuple):
        target.default_value = (*v, 1)
    else:
        nt.links.new(v, target)


def _math(nt, op, a, b):
    m = _node(nt, "ShaderNodeMath", operation=op)
    for sock, v in zip(m.inputs, (a, b)):
        _sock(nt, sock, v)
    return m.outputs["Value"]


def _mix_colour(nt, fac, a, b, blend="MIX"):
    m = _node(nt, "ShaderNodeMix", data_type="RGBA", blend_type=blend)
    for sock, v in ((m.inputs[0], fac), (m.inputs[6], a), (m.inputs[7], b)):
        _sock(nt, sock, v)
    return m.outputs[2]


def _noise(nt, vec, size_m, detail=4.0, rough=0.55, distortion=0.0, scale=(1.0, 1.0, 1.0)):
    """fBm noise with features about `size_m` across; `scale` stretches it per axis (brushing, grain)."""
    mp = _node(nt, "ShaderNodeMapping", vector_type="POINT")
    mp.inputs["Scale"].default_value = tuple(s / size_m for s in scale)
    nt.links.new(vec, mp.inputs["Vector"])
    n = _node(nt, "ShaderNodeTexNoise", noise_type="FBM", Scale=1.0, Detail=detail, Roughness=rough,
              Distortion=distortion)
    nt.links.new(mp.outputs["Vector"], n.inputs["Vector"])
    return n.outputs["Factor"]


def _bricks(nt, vec, w, h, mortar, c1, c2, cm, offset=0.5):
    """Brick texture of w x h bricks (metres, UV space): per-brick colour between c1 and c2, mortar cm;
    returns (colour, mortar factor: 1 in the joints)."""
    b = _node(nt, "ShaderNodeTexBrick", offset=offset, Scale=1.0, **{"Mortar Size": mortar, "Mortar Smooth": 0.1,
              "Brick Width": w, "Row Height": h, "Bias": 0.0})
    b.inputs["Color1"].default_value = (*c1, 1)
    b.inputs["Color2"].default_value = (*c2, 1)
    b.inputs["Mortar"].default_value = (*cm, 1)
    nt.links.new(vec, b.inputs["Vector"])
    return b.outputs["Color"], b.outputs["Factor"]


# --------------------------------------------------------------------------- the families
# each: (nt, p, obj, uv) -> (colour socket, roughness socket or float, height socket or None)

def _wood(nt, p, obj, uv):
    if p["planks"]:  # boards along u; each board its own shade, thin dark gaps
        dark = tuple(c * 0.35 for c in p["color_b"])
        board, gap = _bricks(nt, uv, p["plank_l_m"], p["plank_w_m"], p["gap_m"], p["color_a"], p["color_b"], dark, 0.37)
    else:
        board, gap = p["color_a"], None
    # grain: saw-tooth bands across v (along the boards), bent by noise: latewood lines
    g = p["grain_m"]
    mp = _node(nt, "ShaderNodeMapping", vector_type="POINT")
    mp.inputs["Scale"].default_value = (0.05 / g, 1.0 / g, 0.3 / g)
    nt.links.new(uv, mp.inputs["Vector"])
    w = _node(nt, "ShaderNodeTexWave", wave_type="BANDS", bands_direction="Y", wave_profile="SAW", Scale=0.314,
              Distortion=p["distortion"], Detail=3.0, **{"Detail Scale": 1.5, "Detail Roughness": 0.6})
    nt.links.new(mp.outputs["Vector"], w.inputs["Vector"])
    grain = w.outputs["Factor"]
    col = _mix_colour(nt, 1.0, board, _ramp(nt, grain, (1, 1, 1), (0.62, 0.6, 0.58), 0.4, 1.0), "MULTIPLY")
    rough = _range(nt, grain, p["roughness"] - 0.08, p["roughness"] + 0.08)
    height = grain if gap is None else _math(nt, "SUBTRACT", _math(nt, "MULTIPLY", grain, 0.3), gap)
    return col, rough, height


def _concrete(nt, p, obj, uv):
    blotch = _noise(nt, obj, p["scale_m"], detail=6.0, rough=0.6)
    col = _ramp(nt, blotch, p["color_b"], p["color_a"], 0.3, 0.7)
    pores = _node(nt, "ShaderNodeTexVoronoi", feature="F1", Scale=1.0 / p["pore_m"], Randomness=1.0)
    nt.links.new(obj, pores.inputs["Vector"])
    pits = _range(nt, pores.outputs["Distance"], 0.0, 1.0)
    fine = _noise(nt, obj, 0.01, detail=6.0, rough=0.7)
    height = _math(nt, "ADD", _math(nt, "MULTIPLY", fine, 0.6), _math(nt, "MULTIPLY", pits, 0.4))
    col = _mix_colour(nt, 0.25, col, _ramp(nt, fine, (0.7, 0.7, 0.7), (1, 1, 1)), "MULTIPLY")
    return col, _range(nt, fine, p["roughness"] - 0.05, min(1.0, p["roughness"] + 0.05)), height


def _plaster(nt, p, obj, uv):
    col = _ramp(nt, _noise(nt, obj, p["scale_m"], detail=3.0, rough=0.5), p["color_b"], p["color_a"], 0.35, 0.65)
    return col, p["roughness"], _noise(nt, obj, p["grain_m"], detail=3.0, rough=0.6)


def _tiles(nt, p, obj, uv):
    col, grout = _bricks(nt, uv, p["tile_w_m"], p["tile_h_m"], p["grout_m"], p["color_a"], p["color_b"],
                         p["grout"], p["brick_offset"])
    wobble = _noise(nt, obj, 0.08, detail=2.0)  # glaze waviness: slightly uneven reflections
    rough = _math(nt, "ADD", _math(nt, "MULTIPLY", grout, p["grout_roughness"] - p["roughness"]), p["roughness"])
    height = _math(nt, "SUBTRACT", _math(nt, "MULTIPLY", wobble, 0.1), grout)
    return col, rough, height


def _fabric(nt, p, obj, uv):
    vec = uv
    bands = []
    for axis in ("X", "Y"):
        w = _node(nt, "ShaderNodeTexWave", wave_type="BANDS", bands_direction=axis, wave_profile="SIN",
                  Scale=0.32 / p["thread_m"], Distortion=0.5, Detail=1.0)
        nt.links.new(vec, w.inputs["Vector"])
        bands.append(w.outputs["Factor"])
    weave = _math(nt, "MAXIMUM", *bands)
    fuzz = _noise(nt, obj, 0.05, detail=5.0, rough=0.6)
    col = _ramp(nt, fuzz, p["color_b"], p["color_a"], 0.3, 0.7)
    col = _mix_colour(nt, 0.3, col, _ramp(nt, weave, (0.75, 0.75, 0.75), (1, 1, 1)), "MULTIPLY")
    return col, p["roughness"], weave


def _metal(nt, p, obj, uv):
    brush = _noise(nt, obj, p["brush_m"], detail=2.0, rough=0.5, scale=(0.005, 1.0, 1.0))
    col = _ramp(nt, brush, p["color_b"], p["color_a"])
    smudge = _noise(nt, obj, 0.1, detail=3.0)
    rough = _math(nt, "ADD", _range(nt, brush, -0.05, 0.05), _range(nt, smudge, p["roughness"] - 0.05,
                                                                     p["roughness"] + 0.1))
    return col, rough, brush


def _plastic(nt, p, obj, uv):
    grain = _noise(nt, obj, p["scale_m"], detail=2.0, rough=0.5)
    col = _ramp(nt, _noise(nt, obj, 0.2, detail=2.0), p["color_b"], p["color_a"])
    return col, _range(nt, grain, p["roughness"] - 0.05, p["roughness"] + 0.05), grain


def _paper(nt, p, obj, uv):
    fibres = _noise(nt, obj, p["fibre_m"], detail=6.0, rough=0.65, scale=(1.0, 0.3, 1.0))
    col = _ramp(nt, fibres, p["color_b"], p["color_a"], 0.3, 0.7)
    height = fibres
    if p["corrugated"]:
        w = _node(nt, "ShaderNodeTexWave", wave_type="BANDS", bands_direction="X", wave_profile="SIN",
                  Scale=0.32 / p["flute_m"], Distortion=0.0, Detail=0.0)
        nt.links.new(obj, w.inputs["Vector"])
        height = _math(nt, "ADD", _math(nt, "MULTIPLY", fibres, 0.3), w.outputs["Factor"])
    return col, p["roughness"], height


def _printed(nt, p, obj, uv):
    # blocks: each cell of a square-ish Voronoi is bare stock, ink a or ink b (a flat ramp over the cell's
    # random value); lines of "text" (bands broken into words by noise) in a dark ink over all of them
    cells = _node(nt, "ShaderNodeTexVoronoi", feature="F1", distance="CHEBYCHEV", Scale=1.0 / p["block_m"],
                  Randomness=0.7)
    nt.links.new(obj, cells.inputs["Vector"])
    bw = nt.nodes.new("ShaderNodeRGBToBW")
    nt.links.new(cells.outputs["Color"], bw.inputs["Color"])
    r = nt.nodes.new("ShaderNodeValToRGB")
    r.color_ramp.interpolation = "CONSTANT"
    bare = 1.0 - p["coverage"]
    r.color_ramp.elements[0].position, r.color_ramp.elements[0].color = 0.0, (*p["color_a"], 1)
    r.color_ramp.elements[1].position, r.color_ramp.elements[1].color = bare, (*p["ink_a"], 1)
    e = r.color_ramp.elements.new(bare + p["coverage"] / 2)
    e.color = (*p["ink_b"], 1)
    nt.links.new(bw.outputs["Val"], r.inputs["Fac"])
    lines = _node(nt, "ShaderNodeTexWave", wave_type="BANDS", bands_direction="Z", wave_profile="SIN",
                  Scale=0.32 / p["line_m"], Distortion=0.0, Detail=0.0)
    nt.links.new(obj, lines.inputs["Vector"])
    words = _noise(nt, obj, p["word_m"], detail=1.0, rough=0.5, scale=(1.0, 1.0, 4.0))
    text = _math(nt, "MULTIPLY", _math(nt, "GREATER_THAN", lines.outputs["Factor"], 0.75),
                 _math(nt, "GREATER_THAN", words, 0.55))
    col = _mix_colour(nt, text, r.outputs["Color"], p["text_ink"])
    return col, p["roughness"], text


FAMILY_BUILDERS = {"wood": _wood, "concrete": _concrete, "plaster": _plaster, "tiles": _tiles, "fabric": _fabric,
                   "metal": _metal, "plastic": _plastic, "paper": _paper, "printed": _printed}


def build_family(mat: bpy.types.Material, m: Material) -> None:
    """The material `m` (kind "family") into `mat`'s node tree (a Principled BSDF already there)."""
    p = m.params
    nt = mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    tc = nt.nodes.new("ShaderNodeTexCoord")
    obj = _offset(nt, tc.outputs["Object"], p["offset"])
    uv = _offset(nt, tc.outputs["UV"], p["offset"]) if p["on_room"] else obj  # objects carry no UV in metres
    col, rough, height = FAMILY_BUILDERS[m.family](nt, p, obj, uv)
    _sock(nt, bsdf.inputs["Base Color"], col)
    _sock(nt, bsdf.inputs["Roughness"], rough)
    bsdf.inputs["Metallic"].default_value = p["metallic"]
    bsdf.inputs["Specular IOR Level"].default_value = p["specular"]
    bsdf.inputs["Sheen Weight"].default_value = p["sheen"]
    bsdf.inputs["Coat Weight"].default_value = p["coat"]
    bsdf.inputs["Anisotropic"].default_value = p["anisotropic"]
    if height is not None and p["bump"] > 0:
        bump = _node(nt, "ShaderNodeBump", Strength=p["bump"], Distance=0.002)
        nt.links.new(height, bump.inputs["Height"])
        nt.links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])


def _offset(nt, vec, offset):
    mp = _node(nt, "ShaderNodeMapping", vector_type="POINT")
    mp.inputs["Location"].default_value = tuple(offset)
    nt.links.new(vec, mp.inputs["Vector"])
    return mp.outputs["Vector"]


def build_pbr(mat: bpy.types.Material, m: Material) -> None:
    """A user's PBR folder (`m.maps`, appearance.pbr_maps) as a full PBR material: base colour (times AO),
    roughness, metalness and a tangent-space normal map on the room plane's UV (metres, so the normal
    map's tangents are the UV's), each texture tile `m.scale` metres wide. Data maps read as Non-Color."""
    maps, nt = m.maps, mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    tc = nt.nodes.new("ShaderNodeTexCoord")
    mp = _node(nt, "ShaderNodeMapping", vector_type="POINT")
    mp.inputs["Scale"].default_value = (1.0 / m.scale,) * 3
    nt.links.new(tc.outputs["UV"], mp.inputs["Vector"])

    def tex(role, data):
        t = nt.nodes.new("ShaderNodeTexImage")
        t.image = bpy.data.images.load(maps[role], check_existing=True)
        if data:
            t.image.colorspace_settings.name = "Non-Color"
        nt.links.new(mp.outputs["Vector"], t.inputs["Vector"])
        return t.outputs["Color"]

    col = tex("basecolor", False)
    packed = None
    if "arm" in maps:
        sep = nt.nodes.new("ShaderNodeSeparateColor")
        nt.links.new(tex("arm", True), sep.inputs["Color"])
        packed = {"ao": sep.outputs[0], "roughness": sep.outputs[1], "metallic": sep.outputs[2]}
    ao = tex("ao", True) if "ao" in maps else (packed or {}).get("ao")
    if ao is not None:
        col = _mix_colour(nt, 1.0, col, ao, "MULTIPLY")
    nt.links.new(col, bsdf.inputs["Base Color"])
    for role in ("roughness", "metallic"):
        s = tex(role, True) if role in maps else (packed or {}).get(role)
        if s is not None:
            nt.links.new(s, bsdf.inputs["Roughness" if role == "roughness" else "Metallic"])
    if "normal" in maps:
        n = tex("normal", True)
        if maps.get("normal_dx") == "true":  # DirectX normals: green points down
            sep = nt.nodes.new("ShaderNodeSeparateColor")
            comb = nt.nodes.new("ShaderNodeCombineColor")
            nt.links.new(n, sep.inputs["Color"])
            nt.links.new(sep.outputs[0], comb.inputs[0])
            nt.links.new(_math(nt, "SUBTRACT", 1.0, sep.outputs[1]), comb.inputs[1])
            nt.links.new(sep.outputs[2], comb.inputs[2])
            n = comb.outputs["Color"]
        nm = nt.nodes.new("ShaderNodeNormalMap")
        nt.links.new(n, nm.inputs["Color"])
        nt.links.new(nm.outputs["Normal"], bsdf.inputs["Normal"])
