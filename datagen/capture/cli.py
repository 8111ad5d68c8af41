"""The `capture` subcommand: its arguments (`add_parser`, registered by datagen.cli) and `cmd_capture`."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..guard import float_in, int_in
from .cameras import INTERPOLATIONS, NEW_CAMERAS
from .writer import SCENE, SPLIT, capture_dataset


def cmd_capture(a) -> int:
    rec = capture_dataset(a.model, a.images, a.out, a.markers, transform=a.transform, observations=a.observations,
                          depth=a.depth, input_depth_scale=a.input_depth_scale, depth_scale=a.depth_scale,
                          new_camera=a.new_camera, blank_pixels=a.blank_pixels, max_image_size=a.max_image_size,
                          interpolation=a.interpolation, fit_max_rms_mm=a.fit_max_rms, progress=not a.no_progress)
    sim = rec["similarity"]
    fit = f", fit RMS {sim['fit']['rms_mm']:.2f} mm over {len(sim['fit']['markers'])} markers" if sim.get("fit") else ""
    state = "written" if rec["made"] else "up to date (same options, unchanged inputs)"
    print(f"capture: {len(rec['images'])} images -> {Path(a.out) / SPLIT / SCENE} {state}; similarity "
          f"{sim['source']} (scale {sim['scale']:.6g}{fit}); {len(rec['skipped_unregistered'])} unregistered "
          f"image(s) skipped")
    print(f"next: datagen masks {a.out} --markers {Path(a.out) / 'markers_world.json'}")
    return 0


def _image_size(s: str) -> int:
    """--max-image-size: -1 (no limit) or a side of 8..65536 px (the recipe's resolution bounds, with room)."""
    return -1 if s.strip() == "-1" else int_in(8, 65536, " px (or -1: no limit)")(s)


def add_parser(sub, command) -> argparse.ArgumentParser:
    """The `capture` subcommand, made by the CLI's `command` factory (help format, example epilog)."""
    p = command(sub, "capture", "a COLMAP reconstruction of a real capture as the BOP layout masks/inpaint read: "
                "images (and depth) undistorted to pinhole, one BOP scene with world-to-camera poses in mm, "
                "motion-capture markers mapped into that world frame",
                "datagen capture colmap/sparse/0 --images colmap/images --markers mocap.json "
                "--transform mocap_to_colmap.json --out capture", cmd_capture)
    p.add_argument("model", type=Path, metavar="MODEL",
                   help="COLMAP sparse model folder (cameras, images[, frames, rigs] as .bin or .txt), e.g. sparse/0")
    p.add_argument("--images", type=Path, required=True, metavar="DIR",
                   help="folder the reconstruction was made from (COLMAP's --image_path); image names are relative "
                        "to it")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output dataset root (new, empty, or an earlier capture)")
    p.add_argument("--markers", type=Path, required=True, metavar="FILE",
                   help="motion-capture markers, datagen's world-frame format in mm: {\"frame\": \"world\", "
                        "\"radius\": r, \"scenes\": {\"0\": [[x,y,z],...]}, \"images\": {\"<image name>\": ...}}")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--transform", type=Path, metavar="FILE",
                   help="similarity from motion-capture mm to COLMAP's world: {\"scale\": s, \"rotation\": 3x3, "
                        "\"translation\": [x,y,z]}, x_colmap = s R x_mm + t")
    g.add_argument("--observations", type=Path, metavar="FILE",
                   help="fit the similarity instead: {\"images\": {\"<image name>\": {\"<marker index>\": [u, v]}}} "
                        "pixels in the input images (OpenCV convention), markers seen in >= 2 images")
    p.add_argument("--depth", type=Path, metavar="DIR",
                   help="depth maps aligned with the input images: NAME.geometric.bin / .photometric.bin (COLMAP, "
                        "its units) or NAME-without-extension.png (uint16); without it depth/ is all 0 (no depth: "
                        "masks then keep every projected marker pixel)")
    p.add_argument("--input-depth-scale", type=float_in(0, 1e6, " mm per unit", low_open=True), default=1.0,
                   metavar="MM",
                   help="mm per unit of the input depth PNGs")
    p.add_argument("--depth-scale", type=float_in(0.001, 10, " mm per unit (as output.depth_scale)"), default=0.1,
                   metavar="MM",
                   help="mm per unit of the written uint16 depth")
    p.add_argument("--new-camera", choices=NEW_CAMERAS, default="auto",
                   help="pinhole camera of the undistorted images: colmap (pycolmap.undistort_camera of each "
                        "camera, as COLMAP's image_undistorter), common (one camera for all images, each resampled "
                        "to it with its own distortion removed), same (the input camera's focal lengths, principal "
                        "point and size); auto: colmap when the model's cameras all give the same "
                        "pinhole camera, common otherwise (a BOP dataset has one image size)")
    p.add_argument("--blank-pixels", type=float_in(0, 1, " (a fraction)"), default=0.0, metavar="F",
                   help="--new-camera colmap/common: fraction of blank pixels allowed at the border of any image "
                        "(0: crop to valid)")
    p.add_argument("--max-image-size", type=_image_size, default=-1, metavar="PX",
                   help="--new-camera colmap/common: longest side of the undistorted images (-1: no limit)")
    p.add_argument("--interpolation", choices=sorted(INTERPOLATIONS), default="linear",
                   help="image resampling (depth is always resampled nearest-neighbour)")
    p.add_argument("--fit-max-rms", type=float_in(0, 1000, " mm", low_open=True), default=10.0, metavar="MM",
                   help="--observations: largest RMS marker residual (mm) of the fitted similarity accepted")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p
