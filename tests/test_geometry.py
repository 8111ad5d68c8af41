import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.geometry import (Intrinsics, blender_cam_world_to_opencv, blender_camera_from_K, invert_pose,
                              look_at_cv, make_pose, opencv_cam_world_to_blender, project)


def test_blender_opencv_flip_is_an_involution_and_keeps_the_optical_axis():
    T = make_pose(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [1, 2, 3])
    assert np.allclose(opencv_cam_world_to_blender(blender_cam_world_to_opencv(T)), T)
    cv = blender_cam_world_to_opencv(T)
    # Blender looks down -Z with +Y up; OpenCV looks down +Z with +Y down
    assert np.allclose(cv[:3, 2], -T[:3, 2]) and np.allclose(cv[:3, 1], -T[:3, 1])
    assert np.allclose(cv[:3, 0], T[:3, 0])


def test_look_at_points_the_optical_axis_at_the_target_with_image_up_to_world_up():
    eye, target = np.array([500.0, -300, 400]), np.array([10.0, 20, 30])
    T = look_at_cv(eye, target)
    Tcw = invert_pose(T)
    pc = Tcw[:3, :3] @ target + Tcw[:3, 3]
    assert np.allclose(pc[:2], 0, atol=1e-9) and pc[2] > 0
    # a point above the target appears higher in the image (smaller v)
    K = Intrinsics.from_fov(60, 640, 480).K
    uv = project(K, Tcw[:3, :3], Tcw[:3, 3], np.array([target, target + [0, 0, 50]]))
    assert uv[1, 1] < uv[0, 1]


def test_intrinsics_scaling_keeps_pixel_centre_convention():
    i = Intrinsics(600, 610, 322.5, 237.0, 640, 480)
    s = i.scaled(160, 120)
    # the same ray hits continuous coordinate (u + 0.5) * scale
    assert s.cx == pytest.approx((322.5 + 0.5) / 4 - 0.5) and s.fx == pytest.approx(150)
    c = Intrinsics.from_fov(90, 101, 51)
    assert c.cx == 50 and c.cy == 25 and c.fx == pytest.approx(50.5)


def test_blender_camera_from_K_centred_principal_point_has_no_shift():
    i = Intrinsics(500, 500, 319.5, 239.5, 640, 480)
    p = blender_camera_from_K(i)
    assert p.shift_x == pytest.approx(0) and p.shift_y == pytest.approx(0)
    assert p.lens_mm == pytest.approx(500 * 36 / 640)
    q = blender_camera_from_K(Intrinsics(500, 400, 329.5, 229.5, 640, 480))
    assert q.shift_x == pytest.approx(-10 / 640) and q.shift_y == pytest.approx(-10 / (640 * 0.8))
    assert q.pixel_aspect_y / q.pixel_aspect_x == pytest.approx(500 / 400)


def test_one_camera_check_for_every_reader_of_a_K():
    """`intrinsics_problem` (camera.json, cam_K, the recipe) accepts real cameras, among them a 640x480 LM-O
    K, a telephoto and fx != fy with the principal point off centre, and names what is wrong with the rest."""
    from datagen.bop.reader import check_K
    from datagen.errors import DatagenError
    from datagen.geometry import intrinsics_problem
    for cam in [(572.4, 573.6, 325.3, 242.0, 640, 480), (8000.0, 8000.0, 320, 240, 640, 480),
                (75.0, 82.5, 42.2, 27.6, 80, 60), (100.0, 100.0, -10.0, 250.0, 320, 240)]:
        assert intrinsics_problem(*cam) is None, cam
    bad = {(1e30, 1e30, 320, 240): "field of view", (1e-9, 1e-9, 320, 240): "field of view",
           (600, 600, -1e6, 240): "cx=-1e+06", (600, 600, 320, 1e6): "cy=1e+06", (0, 600, 320, 240): "> 0",
           (600, 100, 320, 240): "aspect", (float("nan"), 600, 320, 240): "finite", ("a", 600, 320, 240): "numbers"}
    for (fx, fy, cx, cy), needle in bad.items():
        assert needle in (intrinsics_problem(fx, fy, cx, cy, 640, 480) or ""), (fx, fy, cx, cy)
    K = [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1]
    assert np.allclose(check_K(K, "f", (640, 480)), np.reshape(K, (3, 3)))
    for raw, needle in ([K[:8], "8 number"], [[0] * 9, "pinhole"], [["x"] * 9, "not a list of numbers"], [None, "not a list of numbers"],
                        [[*K[:8], 2], "pinhole"]):
        with pytest.raises(DatagenError, match=needle):
            check_K(raw, "f: image 0")
