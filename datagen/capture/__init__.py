"""`datagen capture`: a real marker capture reconstructed with COLMAP, as the BOP layout `datagen masks`
and `datagen inpaint` read.

Inputs: a COLMAP sparse model (read with pycolmap; cameras of any perspective COLMAP model, image
poses), the images it was made from, optional depth maps (COLMAP `.bin` depth maps or uint16 PNGs,
aligned with the input images), and a motion-capture markers file in datagen's world-frame format
(mm). The motion-capture frame is related to COLMAP's by a similarity

    x_colmap = scale * R @ x_mocap_mm + t

either given (`--transform FILE`) or fitted (`--observations FILE`: marker pixels in the images,
triangulated in COLMAP's frame, then a least-squares similarity, Umeyama 1991).

Output (a BOP dataset root, one scene):

    OUT/camera.json                       pinhole K of the undistorted images, width, height, depth_scale
                                          (one size for all images: a model whose cameras differ gets one
                                          common pinhole camera, every image resampled to it)
    OUT/train_pbr/000000/rgb/             undistorted images, {im_id:06d}.png (im_id: images in name order)
    OUT/train_pbr/000000/depth/           undistorted depth (nearest neighbour), uint16 x depth_scale = mm;
                                          all 0 ("no depth") when no depth maps are given
    OUT/train_pbr/000000/scene_camera.json  cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
    OUT/train_pbr/000000/scene_gt.json    {im_id: []} (a COLMAP model holds no object poses); scene_gt_info.json alike
    OUT/models/models_info.json           {} (no object models, as a BOP dataset with no objects says)
    OUT/markers_world.json                the markers in the output world frame (for `datagen masks --markers`)
    OUT/similarity.json                   the transform used (reusable as --transform)
    OUT/capture.json                      options, inputs, image list, cameras, fit residuals; written last

The output world frame is COLMAP's world expressed in mm: x_world_mm = x_colmap / scale, so that
cam_R_w2c = R_cam_from_world (COLMAP) and cam_t_w2c = t_cam_from_world / scale.

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), BOP/OpenCV at
(0, 0); K written here is BOP's (cx_bop = cx_colmap - 0.5), and marker observations are read in
OpenCV's convention (integer coordinates at pixel centres, as any OpenCV-based detector reports them).

Modules (each imports only the ones above it, never this package):

    colmap      the COLMAP model (pycolmap), its registered images, depth maps aligned with them
    cameras     the pinhole camera of the undistorted images (colmap, common, same), the remap maps
    similarity  the motion-capture-to-COLMAP similarity: a given transform, or fitted from observations
    plan        every input read and checked before anything is written (`plan_capture`, `Plan`)
    writer      the BOP scene and capture.json (`capture_dataset`, the stage)
    cli         the `capture` subcommand (`add_parser`, `cmd_capture`)
"""
from .cameras import (INTERPOLATIONS, NEW_CAMERAS, NewCamera, blank_fraction, choose_cameras, common_camera,
                      new_camera, undistortion_maps)
from .cli import add_parser, cmd_capture
from .colmap import DEPTH_SUFFIXES, CaptureImage, find_depth, model_file, read_depth_input, read_model
from .plan import Plan, plan_capture
from .similarity import MIN_TRIANGULATION_DEG, Similarity, fit_similarity, load_similarity, triangulate, umeyama
from .writer import MODELS_INFO, RECORD, SCENE, SPLIT, STAGE, capture_dataset

__all__ = ["CaptureImage", "DEPTH_SUFFIXES", "INTERPOLATIONS", "MIN_TRIANGULATION_DEG", "MODELS_INFO", "NEW_CAMERAS",
           "NewCamera", "Plan", "RECORD", "SCENE", "SPLIT", "STAGE", "Similarity", "add_parser", "blank_fraction",
           "capture_dataset", "choose_cameras", "cmd_capture", "common_camera", "find_depth", "fit_similarity",
           "load_similarity", "model_file", "new_camera", "plan_capture", "read_depth_input", "read_model",
           "triangulate", "umeyama", "undistortion_maps"]
