"""Procedural meshes and printed-looking textures for the objects datagen ships.

Everything here is deterministic (fixed parameters and seeds) so `datagen objects` rebuilds
the shipped files bit for bit. Sizes are in millimetres; models are centred on their bounding
box as BOP expects.
"""
from __future__ import annotations

import zlib

import cv2
import numpy as np
import trimesh

from .ply import MeshData

# --------------------------------------------------------------------------- boxes with UV atlas

# (normal, u axis, v axis) per face; u x v = normal, so quads wind counter-clockwise from outside.
_BOX_FACES = [
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
]
ATLAS_COLS, ATLAS_ROWS, CELL_PX = 3, 2, 512


def box_faces_mm(size) -> list[tuple[float, float]]:
    """Physical (width, height) of each atlas face of a box, in the order of _BOX_FACES."""
    h = np.asarray(size, float) / 2
    out = []
    for n, u, v in _BOX_FACES:
        out.append((2 * float(np.abs(np.dot(u, h))), 2 * float(np.abs(np.dot(v, h)))))
    return out


def uv_box(size, colors: np.ndarray | None = None) -> MeshData:
    """A box of `size` (mm) with 4 vertices per face and each face mapped to one atlas cell."""
    h = np.asarray(size, float) / 2
    verts, faces, normals, uvs = [], [], [], []
    for k, (n, u, v) in enumerate(_BOX_FACES):
        n, u, v = (np.asarray(a, float) for a in (n, u, v))
        c = n * np.abs(n @ h)
        hu, hv = np.abs(u @ h), np.abs(v @ h)
        col, row = k % ATLAS_COLS, k // ATLAS_COLS
        u0, v0 = col / ATLAS_COLS, 1.0 - (row + 1) / ATLAS_ROWS
        base = len(verts)
        for s, t in ((0, 0), (1, 0), (1, 1), (0, 1)):
            verts.append(c + (2 * s - 1) * hu * u + (2 * t - 1) * hv * v)
            normals.append(n)
            uvs.append((u0 + s / ATLAS_COLS, v0 + t / ATLAS_ROWS))
        faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    mesh = MeshData(np.array(verts), np.array(faces), np.array(normals), None, np.array(uvs))
    if colors is not None:
        mesh.colors = np.tile(np.asarray(colors, np.uint8), (len(verts), 1))
        mesh.uv = None
    return mesh


def _text(img, s, org, scale, color, thick=2, font=cv2.FONT_HERSHEY_DUPLEX):
    cv2.putText(img, s, org, font, scale, color, thick, cv2.LINE_AA)


def _face_canvas(w_mm, h_mm, px_per_mm=4.0):
    return int(round(w_mm * px_per_mm)), int(round(h_mm * px_per_mm))


def printed_atlas(size, palette: dict, title: str, subtitle: str, seed: int) -> np.ndarray:
    """An RGB atlas that looks like a printed carton: panels, a logo, text lines, a barcode.

    Every face gets different content and nothing is mirror-symmetric, so the object's pose can
    be read from any face.
    """
    rng = np.random.default_rng(seed)
    atlas = np.zeros((ATLAS_ROWS * CELL_PX, ATLAS_COLS * CELL_PX, 3), np.uint8)
    bg, ink, accent, light = (tuple(int(c) for c in palette[k]) for k in ("bg", "ink", "accent", "light"))
    for k, (w_mm, h_mm) in enumerate(box_faces_mm(size)):
        W, H = _face_canvas(w_mm, h_mm)
        face = np.full((H, W, 3), bg, np.uint8)
        big = min(W, H)
        large = W * H >= np.median([a * b for a, b in box_faces_mm(size)]) * 16  # front/back
        cv2.rectangle(face, (0, 0), (W - 1, int(0.08 * H)), accent, -1)               # top band
        cv2.rectangle(face, (0, H - int(0.05 * H)), (int(0.6 * W), H - 1), ink, -1)   # partial foot band
        if k in (0, 1) or (large and k in (2, 3)):
            # main panels: logo at upper left, title, text lines
            r = int(0.18 * big)
            cx, cy = int(0.25 * W), int(0.32 * H)
            cv2.circle(face, (cx, cy), r, light, -1, cv2.LINE_AA)
            cv2.ellipse(face, (cx, cy), (int(0.55 * r), int(0.25 * r)), 35, 0, 360, accent, -1, cv2.LINE_AA)
            cv2.line(face, (cx - int(0.5 * r), cy + int(0.35 * r)), (cx + int(0.5 * r), cy - int(0.35 * r)), ink, 3,
                     cv2.LINE_AA)
            scale = max(0.6, 0.0045 * W)
            _text(face, title if k != 1 else subtitle, (int(0.08 * W), int(0.68 * H)), scale, light, 3)
            for i in range(5):
                y = int(0.76 * H + i * 0.035 * H)
                L = int(W * (0.3 + 0.5 * rng.random()))
                cv2.rectangle(face, (int(0.08 * W), y), (int(0.08 * W) + L, y + max(2, int(0.012 * H))), light, -1)
            _text(face, f"{k + 1}", (int(0.85 * W), int(0.2 * H)), max(0.6, 0.004 * W), light, 2)
        else:
            # side / top / bottom panels: stripes, a barcode or nutrition-like table
            stripes = 3 + k
            for i in range(stripes):
                y = int((0.15 + 0.6 * i / stripes) * H)
                cv2.rectangle(face, (int(0.1 * W), y), (int((0.35 + 0.5 * rng.random()) * W), y + int(0.03 * H)),
                              light if i % 2 else ink, -1)
            if k == 5:  # bottom: barcode
                x = int(0.15 * W)
                while x < int(0.7 * W):
                    wbar = int(rng.integers(2, 7))
                    cv2.rectangle(face, (x, int(0.6 * H)), (x + wbar, int(0.85 * H)), (20, 20, 20), -1)
                    x += wbar + int(rng.integers(2, 6))
            _text(face, title[: max(3, len(title) // 2)] + f" {k + 1}", (int(0.1 * W), int(0.93 * H)),
                  max(0.5, 0.003 * W), light if k % 2 else ink, 2)
            cv2.circle(face, (int(0.82 * W), int(0.22 * H)), max(4, int(0.08 * big)), accent, -1, cv2.LINE_AA)
        cell = cv2.resize(face, (CELL_PX, CELL_PX), interpolation=cv2.INTER_AREA)
        col, row = k % ATLAS_COLS, k // ATLAS_COLS
        atlas[row * CELL_PX:(row + 1) * CELL_PX, col * CELL_PX:(col + 1) * CELL_PX] = cell
    return atlas


# --------------------------------------------------------------------------- lathe meshes


def lathe(profile: np.ndarray, colors: np.ndarray, sections: int = 64) -> MeshData:
    """Revolve a (radius, z) profile about z. Points with radius 0 become single pole vertices.

    `colors` gives one RGB per profile point, so bands can be made sharp by repeating a point
    with a tiny z offset and a new colour.
    """
    theta = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    verts, cols, ring_idx = [], [], []
    for (r, z), c in zip(profile, colors):
        if r < 1e-9:
            ring_idx.append([len(verts)])
            verts.append((0.0, 0.0, z))
            cols.append(c)
        else:
            ring_idx.append(list(range(len(verts), len(verts) + sections)))
            verts += [(r * np.cos(t), r * np.sin(t), z) for t in theta]
            cols += [c] * sections
    faces = []
    for a, b in zip(ring_idx[:-1], ring_idx[1:]):
        for j in range(sections):
            j2 = (j + 1) % sections
            if len(a) == 1 and len(b) == 1:
                continue
            if len(a) == 1:
                faces.append((a[0], b[j], b[j2]))
            elif len(b) == 1:
                faces.append((a[j], b[0], a[j2]))
            else:
                faces += [(a[j], b[j], b[j2]), (a[j], b[j2], a[j2])]
    faces = np.array(faces)
    verts = np.array(verts)
    # orient outward: the profile direction decides winding; flip if the volume is negative
    tm = trimesh.Trimesh(verts, faces, process=False)
    if tm.volume < 0:
        faces = faces[:, ::-1]
    return MeshData(verts, faces, None, np.array(cols, np.uint8), None)


def tube_along_arc(center, radius_major, ry, rz_radial, phi0, phi1, n_arc=40, n_ring=20) -> MeshData:
    """An elliptical tube following an arc in the xz plane (a mug handle), open at both ends."""
    center = np.asarray(center, float)
    phis = np.linspace(phi0, phi1, n_arc)
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    verts = []
    for p in phis:
        radial = np.array([np.cos(p), 0.0, np.sin(p)])
        c = center + radius_major * radial
        for a in ang:
            verts.append(c + rz_radial * np.cos(a) * radial + ry * np.sin(a) * np.array([0, 1.0, 0]))
    faces = []
    for i in range(n_arc - 1):
        for j in range(n_ring):
            j2 = (j + 1) % n_ring
            a0, a1, b0, b1 = i * n_ring + j, i * n_ring + j2, (i + 1) * n_ring + j, (i + 1) * n_ring + j2
            faces += [(a0, b0, b1), (a0, b1, a1)]
    verts, faces = np.array(verts), np.array(faces)
    # outward normals point away from the tube's centre line
    tm = trimesh.Trimesh(verts, faces, process=False)
    centre_line = center + radius_major * np.stack([np.cos(phis), 0 * phis, np.sin(phis)], 1)
    fc = tm.triangles_center
    nearest = centre_line[np.argmin(np.linalg.norm(fc[:, None] - centre_line[None], axis=2), axis=1)]
    if np.mean(np.sum(tm.face_normals * (fc - nearest), axis=1)) < 0:
        faces = faces[:, ::-1]
    return MeshData(verts, faces)


def concat(meshes: list[MeshData]) -> MeshData:
    verts, faces, cols, off = [], [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + off)
        cols.append(m.colors)
        off += len(m.vertices)
    return MeshData(np.concatenate(verts), np.concatenate(faces), None, np.concatenate(cols).astype(np.uint8))


def centre_on_bbox(mesh: MeshData) -> MeshData:
    c = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    mesh.vertices = mesh.vertices - c
    return mesh


def with_smooth_normals(mesh: MeshData) -> MeshData:
    mesh.normals = np.asarray(mesh.trimesh().vertex_normals)
    return mesh


# --------------------------------------------------------------------------- the shipped objects

def can_mesh() -> MeshData:
    """002_master_chef_can-like: r 51 mm, h 140 mm, banded label (continuous symmetry about z)."""
    R, H = 51.0, 140.0
    silver_top, silver_bot = (205, 205, 210), (150, 150, 155)
    blue, yellow, red, white = (30, 60, 150), (230, 190, 40), (190, 30, 30), (235, 235, 230)
    z0, z1 = -H / 2, H / 2
    eps = 0.05
    pts = [((0, z0), silver_bot), ((R - 4, z0), silver_bot), ((R, z0 + 3), silver_bot),
           ((R, z0 + 8), silver_bot), ((R, z0 + 8 + eps), blue),
           ((R, -25), blue), ((R, -25 + eps), red), ((R, -18), red), ((R, -18 + eps), blue),
           ((R, 10), blue), ((R, 10 + eps), yellow), ((R, 34), yellow), ((R, 34 + eps), white),
           ((R, 45), white), ((R, 45 + eps), blue),
           ((R, z1 - 8), blue), ((R, z1 - 8 + eps), silver_top), ((R, z1 - 3), silver_top),
           ((R - 4, z1), silver_top), ((R - 12, z1 - 1.5), (175, 175, 180)), ((0, z1 - 1.5), silver_top)]
    prof = np.array([p for p, _ in pts])
    cols = np.array([c for _, c in pts])
    return with_smooth_normals(centre_on_bbox(lathe(prof, cols, sections=72)))


def mug_mesh() -> MeshData:
    """025_mug-like: r 43 mm, h 96 mm, wall 4 mm, a C-shaped handle (no symmetry)."""
    R, H, wall, base = 43.0, 96.0, 4.0, 7.0
    red, dark = (180, 30, 35), (140, 22, 28)
    z0, z1 = -H / 2, H / 2
    pts = [((0, z0), red), ((R - 3, z0), red), ((R, z0 + 3), red), ((R, z1 - 1), red), ((R - 1, z1), red),
           ((R - wall + 1, z1), dark), ((R - wall, z1 - 1), dark), ((R - wall, z0 + base + 3), dark),
           ((R - wall - 3, z0 + base), dark), ((0, z0 + base), dark)]
    body = lathe(np.array([p for p, _ in pts]), np.array([c for _, c in pts]), sections=72)
    handle = tube_along_arc((R - 2.0, 0.0, 2.0), 30.0, 7.0, 3.5, -np.pi / 2, np.pi / 2)
    handle.colors = np.tile(np.array(red, np.uint8), (len(handle.vertices), 1))
    return with_smooth_normals(centre_on_bbox(concat([body, handle])))


# Palettes are RGB.
TEABOX = dict(size=(142.0, 74.0, 66.0), title="EARL GREY", subtitle="TEA 25 BAGS",
              palette=dict(bg=(150, 25, 35), ink=(40, 20, 20), accent=(220, 180, 60), light=(245, 235, 215)))
SUGARBOX = dict(size=(92.0, 176.0, 45.0), title="SUGAR", subtitle="PURE CANE",
                palette=dict(bg=(235, 225, 120), ink=(30, 60, 140), accent=(200, 40, 40), light=(250, 250, 245)))
PUDDINGBOX = dict(size=(110.0, 89.0, 35.0), title="PUDDING", subtitle="CHOCOLATE",
                  palette=dict(bg=(95, 55, 30), ink=(240, 210, 150), accent=(230, 120, 40), light=(250, 240, 225)))
# Not shipped: the unseen objects (objects.build_unseen_library), other sizes, inks and words.
CEREAL = dict(size=(195.0, 280.0, 68.0), title="OAT CRUNCH", subtitle="WHOLE GRAIN",
              palette=dict(bg=(40, 120, 60), ink=(250, 245, 230), accent=(240, 150, 30), light=(250, 245, 200)))
BOOK = dict(size=(150.0, 225.0, 28.0), title="FIELD NOTES", subtitle="VOLUME TWO",
            palette=dict(bg=(25, 45, 90), ink=(235, 200, 90), accent=(200, 60, 50), light=(240, 235, 225)))


def bottle_mesh() -> MeshData:
    """A bottle: r 36 mm, h 210 mm, a shoulder and neck, green glass-like body, a white label band, red cap
    (continuous symmetry about z)."""
    green, white, red, dark = (40, 110, 70), (240, 240, 232), (200, 35, 40), (25, 70, 45)
    eps = 0.05
    pts = [((0, -105), dark), ((33, -105), dark), ((36, -101), green), ((36, -60), green),
           ((36, -60 + eps), white), ((36, 10), white), ((36, 10 + eps), green), ((36, 40), green),
           ((30, 62), green), ((14, 78), green), ((13, 88), green), ((13, 88 + eps), red), ((14, 90), red),
           ((14, 104), red), ((12, 105), red), ((0, 105), red)]
    prof = np.array([p for p, _ in pts])
    cols = np.array([c for _, c in pts])
    return with_smooth_normals(centre_on_bbox(lathe(prof, cols, sections=72)))


def carton(spec: dict, name: str) -> tuple[MeshData, np.ndarray]:
    atlas = printed_atlas(spec["size"], spec["palette"], spec["title"], spec["subtitle"], seed=zlib.crc32(name.encode()))
    return uv_box(spec["size"]), atlas


def wood_block_mesh() -> MeshData:
    """036_wood_block-like: 86 x 86 x 200 mm, plain wood colour (discrete symmetries)."""
    return uv_box((86.0, 86.0, 200.0), colors=np.array([196, 156, 104], np.uint8))


# --------------------------------------------------------------------------- distractor primitives

PRIMITIVES = ("box", "sphere", "cylinder", "cone", "torus", "capsule")


def primitive_mesh(kind: str, dims) -> MeshData:
    """A distractor shape; `dims` (mm) are (x, y, z) extents, interpreted per kind."""
    a, b, c = (float(d) for d in dims)
    if kind == "box":
        tm = trimesh.creation.box((a, b, c))
    elif kind == "sphere":
        tm = trimesh.creation.icosphere(subdivisions=3, radius=a / 2)
    elif kind == "cylinder":
        tm = trimesh.creation.cylinder(radius=a / 2, height=c, sections=32)
    elif kind == "cone":
        tm = trimesh.creation.cone(radius=a / 2, height=c, sections=32)
    elif kind == "torus":
        tm = trimesh.creation.torus(major_radius=a / 2 - b / 4, minor_radius=b / 4, major_sections=32,
                                    minor_sections=16)
    elif kind == "capsule":
        tm = trimesh.creation.capsule(height=max(c - a, 1.0), radius=a / 2, count=[16, 16])
    else:
        raise ValueError(f"unknown primitive '{kind}'")
    v = np.asarray(tm.vertices, float)
    v -= (v.min(0) + v.max(0)) / 2
    return MeshData(v, np.asarray(tm.faces), np.asarray(tm.vertex_normals, float))
