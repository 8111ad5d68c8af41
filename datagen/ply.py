"""BOP-flavoured PLY files: mm, binary, with the type names the BOP toolkit accepts.

trimesh reads PLY well but writes `s`/`t` for texture coordinates and no `TextureFile`
comment; BOP models use `texture_u`/`texture_v` and `float`/`uchar`/`int` type names, so the
writer is ours and the reader is trimesh's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .errors import DatagenError
from .fileio import check_size, write_bytes_atomic

# BOP's largest models (T-LESS reconstructions, ITODD) are tens of MiB; a PLY 10x the largest is no
# object model, and trimesh would read all of it before any check.
PLY_MAX_BYTES = 512 << 20


@dataclass
class MeshData:
    """A triangle mesh in model coordinates (mm) with optional per-vertex colour or UV texture."""
    vertices: np.ndarray              # (N, 3) float
    faces: np.ndarray                 # (F, 3) int
    normals: np.ndarray | None = None  # (N, 3)
    colors: np.ndarray | None = None   # (N, 3) uint8
    uv: np.ndarray | None = None       # (N, 2) float, v up (OpenGL / BOP)
    texture: Path | None = None        # image file for uv

    def trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def vertex_normals(self) -> np.ndarray:
        if self.normals is not None:
            return self.normals
        return np.asarray(self.trimesh().vertex_normals)


def write_ply(path: str | Path, mesh: MeshData, texture_name: str | None = None) -> None:
    path = Path(path)
    n = len(mesh.vertices)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if mesh.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    v = np.zeros(n, dtype=fields)
    v["x"], v["y"], v["z"] = mesh.vertices.T
    # rounded (and -0.0 made 0.0): the last bits of averaged normals differ between CPUs' SIMD paths,
    # and the files must be bit-identical on every machine
    nrm = np.round(np.asarray(mesh.vertex_normals(), float), 6) + 0.0
    v["nx"], v["ny"], v["nz"] = nrm.T
    if mesh.colors is not None:
        v["red"], v["green"], v["blue"] = np.asarray(mesh.colors, np.uint8).T
    if mesh.uv is not None:
        v["texture_u"], v["texture_v"] = np.asarray(mesh.uv).T
    f = np.zeros(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    f["n"] = 3
    f["idx"] = mesh.faces
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment created by datagen"]
    if texture_name:
        header.append(f"comment TextureFile {texture_name}")
    header.append(f"element vertex {n}")
    header += [f"property {names[t]} {name}" for name, t in fields]
    header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode() + v.tobytes() + f.tobytes()
    write_bytes_atomic(path, data)


def read_ply(path: str | Path) -> MeshData:
    """Load a BOP model PLY (vertex colours or UV + TextureFile) without merging vertices."""
    path = Path(path)
    if not path.is_file():
        raise DatagenError(f"{path}: model file not found")
    check_size(path, PLY_MAX_BYTES, "object model (PLY)")
    try:
        tm = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise DatagenError(f"{path}: cannot read PLY ({e})") from None
    problem = mesh_problem(tm)
    if problem:
        raise DatagenError(f"{path}: {problem}")
    colors = uv = texture = None
    with open(path, "rb") as f:  # the header only
        header = f.read(4096).split(b"end_header")[0].decode("latin-1")
    tex_name = None
    for line in header.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0] == "comment" and parts[1] == "TextureFile":
            tex_name = " ".join(parts[2:])
    visual = tm.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None:
        uv = np.asarray(visual.uv, float)
        if tex_name:
            texture = path.parent / tex_name
            if not texture.is_file():
                raise DatagenError(f"{path}: TextureFile '{tex_name}' not found beside the model")
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    normals = None
    if "vertex_normals" in tm._cache:
        normals = np.asarray(tm.vertex_normals, float)
    return MeshData(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64), normals, colors, uv, texture)


def mesh_problem(tm: trimesh.Trimesh) -> str | None:
    """Why a loaded mesh cannot be a model (no faces, a non-finite vertex, a face naming no vertex),
    or None: sampling, ray casting and rendering all fail on these, far from the file."""
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces)
    if len(f) == 0:
        return "PLY has no faces; BOP models must be triangle meshes"
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if len(bad):
        return (f"vertex {bad[0]} is {v[bad[0]].tolist()} ({len(bad)} non-finite vertex(es)); every vertex "
                f"needs three finite coordinates in mm: fix or remove them in your mesh tool and export again")
    if f.min() < 0 or f.max() >= len(v):
        return f"a face refers to vertex {int(f.max() if f.max() >= len(v) else f.min())} of {len(v)}; export the mesh again"
    return None
