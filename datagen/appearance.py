"""What realistic scenes look like, as plain parameters: material families with their palettes, a
user's PBR texture folders, HDRIs and their bright spots, colour temperatures. Plain numpy, seeded
by the caller's generator; `datagen.render.materials` and `datagen.render.lights` realise them.

Colours are sampled in HSV on the sRGB scale (as palettes are quoted) with low saturation, as real
interiors are (mean HSV saturation of indoor photos ~0.2-0.4), and stored linear (Blender's node
colours are scene-linear).
"""
from __future__ import annotations

import colorsys
import functools
import importlib.util
import re
from pathlib import Path

import cv2
import numpy as np

from .errors import DatagenError

FAMILIES = ("wood", "concrete", "plaster", "tiles", "fabric", "metal", "plastic", "paper", "printed")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".hdr")
HDRI_SUFFIXES = (".exr", ".hdr")

# palettes: (weight, hue range deg, saturation range, value range), sRGB-scale HSV
PALETTES: dict[str, list[tuple[float, tuple, tuple, tuple]]] = {
    "wood": [(0.5, (20, 38), (0.35, 0.6), (0.35, 0.7)),      # oak, pine, beech
             (0.3, (10, 28), (0.4, 0.65), (0.18, 0.38)),     # walnut, mahogany
             (0.2, (30, 45), (0.15, 0.35), (0.6, 0.8))],     # bleached, ash
    "concrete": [(1.0, (0, 360), (0.0, 0.07), (0.38, 0.7))],
    "plaster": [(0.5, (30, 60), (0.02, 0.12), (0.78, 0.95)),  # whites, creams
                (0.3, (0, 360), (0.0, 0.06), (0.55, 0.85)),   # greys
                (0.2, (90, 230), (0.08, 0.22), (0.6, 0.85))],  # pale greens, blues
    "tiles": [(0.4, (0, 360), (0.0, 0.05), (0.75, 0.95)),     # white and grey glaze
              (0.3, (25, 45), (0.1, 0.3), (0.55, 0.85)),      # beige, sand
              (0.15, (15, 25), (0.45, 0.6), (0.45, 0.65)),    # terracotta
              (0.15, (150, 220), (0.15, 0.35), (0.4, 0.7))],  # muted blue-green
    "fabric": [(0.4, (0, 360), (0.05, 0.2), (0.2, 0.7)),      # greys, heathers
               (0.4, (0, 360), (0.2, 0.5), (0.2, 0.55)),      # dyed
               (0.2, (25, 45), (0.15, 0.35), (0.55, 0.8))],   # linen, canvas
    "metal": [(0.6, (200, 230), (0.0, 0.04), (0.75, 0.93)),   # steel, aluminium (F0)
              (0.2, (38, 48), (0.35, 0.55), (0.8, 0.95)),     # brass
              (0.2, (15, 25), (0.35, 0.55), (0.8, 0.95))],    # copper, bronze
    "plastic": [(0.5, (0, 360), (0.2, 0.65), (0.25, 0.85)),
                (0.5, (0, 360), (0.0, 0.12), (0.1, 0.92))],
    "paper": [(0.5, (25, 38), (0.3, 0.5), (0.45, 0.68)),      # cardboard
              (0.5, (30, 60), (0.0, 0.1), (0.82, 0.96))],     # paper
    "printed": [(0.7, (0, 360), (0.0, 0.06), (0.85, 0.97)),   # white stock (the inks are drawn apart)
                (0.3, (25, 45), (0.2, 0.4), (0.5, 0.7))],     # kraft
}


def srgb_to_linear(c) -> np.ndarray:
    c = np.asarray(c, float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _palette_colour(rng: np.random.Generator, family: str) -> tuple[np.ndarray, int]:
    """A linear RGB colour from one of the family's palettes, and which palette."""
    pals = PALETTES[family]
    w = np.array([p[0] for p in pals])
    k = int(rng.choice(len(pals), p=w / w.sum()))
    _, hr, sr, vr = pals[k]
    h, s, v = rng.uniform(*hr) / 360.0 % 1.0, rng.uniform(*sr), rng.uniform(*vr)
    return srgb_to_linear(colorsys.hsv_to_rgb(h, s, v)), k


def _shade(rng, c: np.ndarray, spread: float) -> np.ndarray:
    """A nearby shade of `c` (value scaled by up to +-spread, a slight hue drift): the second colour of
    a family's low-contrast variation."""
    return np.clip(c * rng.uniform(1 - spread, 1 + spread) * (1 + rng.normal(0, spread / 4, 3)), 0, 1)


def _r(x) -> tuple:
    return tuple(round(float(v), 4) for v in np.atleast_1d(x))


def sample_family(rng: np.random.Generator, family: str, on_room: bool) -> dict:
    """The parameters of one material of a family (sizes in metres, Blender's object space).

    `on_room`: the surface has in-plane coordinates (UV in metres), so 2D layouts (planks, tiles) apply.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown material family {family!r}; choose from {list(FAMILIES)}")
    c, pal = _palette_colour(rng, family)
    p = {"color_a": _r(c), "color_b": _r(_shade(rng, c, 0.25)), "palette": pal, "on_room": on_room,
         "offset": _r(rng.uniform(-100, 100, 3)), "metallic": 0.0, "specular": 0.5,
         "sheen": 0.0, "coat": 0.0, "anisotropic": 0.0}
    u = rng.uniform
    if family == "wood":
        p.update(roughness=u(0.35, 0.7), bump=u(0.05, 0.2), grain_m=u(0.004, 0.012), distortion=u(2, 8),
                 planks=on_room, plank_w_m=u(0.08, 0.22), plank_l_m=u(0.6, 2.0), gap_m=u(0.0008, 0.002),
                 coat=float(rng.choice([0.0, u(0.2, 0.6)])), color_b=_r(_shade(rng, c, 0.4)))
    elif family == "concrete":
        p.update(roughness=u(0.75, 0.95), bump=u(0.1, 0.35), scale_m=u(0.15, 0.6), pore_m=u(0.002, 0.006),
                 specular=u(0.3, 0.5))
    elif family == "plaster":
        p.update(roughness=u(0.6, 0.9), bump=u(0.04, 0.15), scale_m=u(0.3, 1.5), grain_m=u(0.001, 0.004),
                 color_b=_r(_shade(rng, c, 0.08)))
    elif family == "tiles":
        tile = u(0.1, 0.6)
        p.update(roughness=u(0.05, 0.3), grout_roughness=u(0.7, 0.95), bump=u(0.2, 0.5),
                 tile_w_m=tile * float(rng.choice([1.0, 1.0, 2.0])), tile_h_m=tile, grout_m=u(0.002, 0.006),
                 brick_offset=float(rng.choice([0.0, 0.5])), color_b=_r(_shade(rng, c, 0.06)),
                 grout=_r(srgb_to_linear(np.full(3, u(0.35, 0.8)))), specular=u(0.5, 0.7))
    elif family == "fabric":
        p.update(roughness=u(0.8, 1.0), bump=u(0.1, 0.3), thread_m=u(0.003, 0.008), sheen=u(0.3, 1.0),
                 specular=u(0.2, 0.4))
    elif family == "metal":
        p.update(roughness=u(0.15, 0.45), bump=u(0.01, 0.05), brush_m=u(0.0005, 0.002), metallic=1.0,
                 anisotropic=u(0.3, 0.8), color_b=_r(_shade(rng, c, 0.05)))
    elif family == "plastic":
        p.update(roughness=u(0.15, 0.6), bump=u(0.0, 0.05), scale_m=u(0.002, 0.01), specular=u(0.4, 0.6),
                 coat=float(rng.choice([0.0, 0.0, u(0.2, 0.8)])), color_b=_r(_shade(rng, c, 0.04)))
    elif family == "printed":  # packaging, labels, a printed board: blocks of ink and lines of text
        def ink():
            return _r(srgb_to_linear(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.5, 0.95), rng.uniform(0.25, 0.9))))
        p.update(roughness=u(0.25, 0.6), bump=u(0.0, 0.03), block_m=u(0.008, 0.05), ink_a=ink(), ink_b=ink(),
                 coverage=u(0.3, 0.7), text_ink=_r(srgb_to_linear(np.full(3, u(0.03, 0.2)))),
                 line_m=u(0.0015, 0.004), word_m=u(0.004, 0.012), specular=u(0.4, 0.6),
                 coat=float(rng.choice([0.0, u(0.2, 0.7)])))
    elif family == "paper":
        p.update(roughness=u(0.8, 0.95), bump=u(0.02, 0.1), fibre_m=u(0.001, 0.004), specular=u(0.2, 0.4),
                 corrugated=bool(pal == 0 and rng.random() < 0.5), flute_m=u(0.004, 0.008),
                 color_b=_r(_shade(rng, c, 0.1)))
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in p.items()}


# --------------------------------------------------------------------------- a user's PBR folders

_MAP_TOKENS = {
    "basecolor": {"basecolor", "base", "albedo", "diffuse", "diff", "color", "colour", "col"},
    "roughness": {"roughness", "rough", "rgh"},
    "normal": {"normal", "normalgl", "normaldx", "nor", "nrm", "norm"},
    "metallic": {"metallic", "metalness", "metal", "mtl"},
    "ao": {"ao", "ambientocclusion", "occlusion"},
    "arm": {"arm"},  # Poly Haven: AO, roughness, metalness packed in R, G, B
}


def _tokens(p: Path) -> set[str]:
    return {t for t in re.split(r"[^a-z0-9]+", p.stem.lower()) if t}


def read_any_image(path: Path) -> np.ndarray:
    """Decode an image fully (PNG, JPEG, TIFF, EXR, HDR) as float32, or fail naming the file: a map
    Blender cannot read would render pink, not fail. Its size is read from the header first: a map of
    more than `fileio.MAX_IMAGE_PIXELS` is refused before it is decoded."""
    from .fileio import check_image_size
    check_image_size(path, fix="downscale it (e.g. to 8192 px wide), or remove it from the folder")
    if path.suffix.lower() == ".exr":
        import OpenEXR
        try:
            with OpenEXR.File(str(path), separate_channels=True) as f:
                ch = f.parts[0].channels
                names = [n for n in ("R", "G", "B") if n in ch] or list(ch)[:1]
                return np.stack([np.asarray(ch[n].pixels, np.float32) for n in names], -1)
        except Exception as e:
            raise DatagenError(f"{path}: unreadable EXR ({e}); export the map again") from None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if img is None or img.size == 0:
        raise DatagenError(f"{path}: missing or unreadable image; replace or remove the file")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img.astype(np.float32)


def pbr_maps(folder: Path) -> dict[str, str]:
    """The maps of one PBR texture folder by role (ambientCG `*_Color/_Roughness/_NormalGL/_Metalness/
    _AmbientOcclusion`, Poly Haven `*_diff/_rough/_nor_gl/_metal/_ao/_arm`, or plain `basecolor`,
    `albedo`, ...). OpenGL normals are preferred to DirectX ones (`normal_dx: true` marks the latter)."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    out: dict[str, str] = {}
    for role, toks in _MAP_TOKENS.items():
        cand = [p for p in files if _tokens(p) & toks]
        if role == "basecolor":  # "base" or "color" must not catch e.g. "Color_Displacement"
            cand = [p for p in cand if not _tokens(p) & {"displacement", "disp", "height", "normal", "nor"}]
        if role == "normal":
            cand.sort(key=lambda p: ("dx" in _tokens(p) or "normaldx" in _tokens(p), p.name))
            if cand and ("dx" in _tokens(cand[0]) or "normaldx" in _tokens(cand[0])):
                out["normal_dx"] = "true"
        if cand:
            out[role] = str(cand[0])
    if "basecolor" not in out:
        raise DatagenError(
            f"{folder}: PBR texture folder without a base colour map (found: "
            f"{', '.join(p.name for p in files) or 'no images'}); add a map named like *_basecolor, *_albedo, "
            f"*_Color (ambientCG) or *_diff (Poly Haven), or remove the folder from room.texture_dir")
    return out


@functools.lru_cache(maxsize=64)
def _checked(path: str, mtime: float) -> bool:
    read_any_image(Path(path))
    return True


def room_textures(texture_dir: Path | None) -> tuple[list[str], list[dict]]:
    """`room.texture_dir`'s loose images (colour only) and PBR folders (one subfolder per material),
    each map decoded once to fail early, naming the file, before anything is rendered."""
    if texture_dir is None:
        return [], []
    d = Path(texture_dir)
    if not d.is_dir():
        raise DatagenError(f"{d}: room.texture_dir is not a folder; set it to a folder of images or of PBR "
                           f"texture folders, or remove the field")
    images = sorted(str(p) for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    folders = [pbr_maps(p) for p in sorted(d.iterdir()) if p.is_dir() and not p.name.startswith(".")]
    if not images and not folders:  # no texture would be drawn, silently
        found = sorted(p.name for p in d.iterdir() if not p.name.startswith("."))
        raise DatagenError(f"{d}: room.texture_dir holds no images ({', '.join(IMAGE_SUFFIXES)}) and no PBR texture "
                           f"folders (found: {', '.join(found[:8]) or 'nothing'}{', ...' if len(found) > 8 else ''}); "
                           f"add textures, or remove the field")
    for path in images + [v for m in folders for k, v in m.items() if k != "normal_dx"]:
        _checked(path, Path(path).stat().st_mtime)
    return images, folders


# --------------------------------------------------------------------------- HDRIs

def bundled_hdri_dir() -> Path:
    """The eight CC0 maps the bpy wheel ships (`bpy/<ver>/datafiles/studiolights/world`), found from
    the package's location without importing bpy."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise DatagenError("bpy is not installed: the bundled HDRIs come with it; set lights.hdri_dir")
    root = Path(spec.origin).parent
    # once bpy runs, its own scripts/modules/bpy comes first on sys.path: the version folder is then above it
    for base in (root, *root.parents[:4]):
        found = sorted(base.glob("*/datafiles/studiolights/world")) or sorted(base.glob("datafiles/studiolights/world"))
        if found:
            return found[-1]
    raise DatagenError(f"{root}: no datafiles/studiolights/world in the bpy package; set lights.hdri_dir")


def hdri_files(hdri_dir: Path | None) -> list[str]:
    d = bundled_hdri_dir() if hdri_dir is None else Path(hdri_dir)
    if not d.is_dir():
        raise DatagenError(f"{d}: lights.hdri_dir is not a folder; set it to a folder of equirectangular "
                           f".exr or .hdr maps")
    files = sorted(str(p) for p in d.iterdir() if p.is_file() and p.suffix.lower() in HDRI_SUFFIXES)
    if not files:
        raise DatagenError(f"{d}: lights.hdri_dir holds no .exr or .hdr maps")
    return files


@functools.lru_cache(maxsize=32)
def hdri_stats(path: str) -> dict:
    """What the scene and the twins' influence region need from an HDRI: its mean radiance over the
    upper hemisphere, cosine-weighted (`strength` is relative to it, so every map lights alike), and
    its bright spots as distant lights (map directions, before rotation)."""
    img = read_any_image(Path(path))
    if img.ndim != 3 or img.shape[2] < 3:
        raise DatagenError(f"{path}: not an RGB radiance map (3 channels)")
    bad = ~np.isfinite(img[..., :3])
    if bad.any():  # a NaN or inf would make the sky's mean NaN (and the render black or white)
        y, x = np.argwhere(bad.any(-1))[0]
        nan = int(np.isnan(img[..., :3]).sum())
        raise DatagenError(f"{path}: {nan} NaN and {int(bad.sum()) - nan} infinite value(s) in its RGB (the first at "
                           f"row {y}, column {x}): a radiance map needs finite values; repair or re-export the map, or "
                           f"remove it from lights.hdri_dir")
    img = np.maximum(img[..., :3], 0.0)  # lossy EXR codecs leave tiny negatives
    H, W = img.shape[:2]
    if W != 2 * H:
        raise DatagenError(f"{path}: {W}x{H} is not an equirectangular map (width = 2 x height)")
    if H > 256:  # 256 x 512 keeps spots of ~0.7 deg, and the statistics cost little
        img = cv2.resize(img, (512, 256), interpolation=cv2.INTER_AREA)
        H, W = 256, 512
    L = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    elev = np.pi / 2 - (np.arange(H) + 0.5) / H * np.pi
    solid = (np.cos(elev) * (np.pi / H) * (2 * np.pi / W))[:, None] * np.ones((1, W))
    up = elev > 0
    cosw = np.sin(np.maximum(elev, 0))[:, None] * solid
    mean_up = float((L * cosw)[up].sum() / cosw[up].sum())
    if not mean_up > 0:
        raise DatagenError(f"{path}: the map's upper hemisphere is black (every value 0); it would light nothing. A "
                           f"map made from NaN or infinite values reads so: Radiance .hdr (RGBE) stores them as 0, "
                           f"while an EXR keeps them and is refused by name; re-export it from finite values, or "
                           f"remove it from lights.hdri_dir")
    return {"mean_up": mean_up, "suns": _bright_spots(L, solid, elev, mean_up)}


SPOT_RADIANCE = 20.0  # a bright spot: radiance above this many times the upper mean
SPOT_SHARE = 0.005  # ... holding at least this share of the map's light


def _bright_spots(L, solid, elev, mean_up) -> list[dict]:
    """Connected pixels far brighter than the sky's mean (sun, lamps, windows) holding a sizeable share
    of the light: each casts a marker shadow of its own, like a light, and becomes a distant light
    (unit direction in the map's frame, angular radius in degrees covering every pixel of it)."""
    H, W = L.shape
    bright = (L > SPOT_RADIANCE * mean_up).astype(np.uint8)
    n, lab = cv2.connectedComponents(bright, connectivity=8)
    total = float((L * solid).sum())
    az = np.pi - 2 * np.pi * (np.arange(W) + 0.5) / W  # Blender: u = (pi - atan2(y, x)) / 2 pi
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], se * np.ones((1, W))], -1)
    pix = np.pi / H  # one pixel's angular size
    out = []
    for k in range(1, n):
        m = lab == k
        w = (L * solid)[m]
        if w.sum() < SPOT_SHARE * total:
            continue
        d = (dirs[m] * w[:, None]).sum(0)
        d /= np.linalg.norm(d)
        ang = np.degrees(np.arccos(np.clip(dirs[m] @ d, -1, 1)).max() + pix)
        out.append({"direction": _r(d), "radius_deg": round(float(ang), 3), "share": round(float(w.sum() / total), 4)})
    return out


def rotate_z(v, deg: float) -> np.ndarray:
    """A map direction in the world: the environment's mapping turns the lookup by +deg about z, so
    the map turns by -deg."""
    a = np.radians(-deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return R @ np.asarray(v, float)
