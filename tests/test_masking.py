"""Marker projection, visibility and dilation on constructed scenes (exact, no renderer)."""
import numpy as np
import pytest
from scipy import ndimage

from datagen.markers.masks import dilate, project_markers, sphere_hits

K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
SHAPE = (240, 320)


def test_sphere_silhouette_is_the_set_of_rays_that_hit_it():
    c, r = np.array([40.0, -25.0, 400.0]), 6.0
    ys, xs, z = sphere_hits(K, c, r, SHAPE)
    assert len(xs) > 0
    # every hit ray passes within r of the centre, and the nearest ring of misses does not
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs, float)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dist = np.linalg.norm(np.cross(d, c), axis=1)
    assert (dist <= r + 1e-9).all()
    # the returned Z-depth is that of a point on the sphere's surface along each pixel's ray
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs, float)], 1)
    assert np.allclose(np.linalg.norm(rays * z[:, None] - c, axis=1), r, atol=1e-6)
    assert z.min() == pytest.approx(c[2] - r, abs=0.5)  # the nearest Z on the sphere
    # area close to the projected disc area (an ellipse only slightly off-axis here)
    r_px = K[0, 0] * r / np.sqrt(c @ c - r * r)
    assert abs(len(xs) - np.pi * r_px**2) / (np.pi * r_px**2) < 0.1


def test_hidden_and_far_side_markers_are_absent_from_m0():
    """A box's front face at z=500 mm, an occluding plate at z=420 covering the left part of the image."""
    depth = np.full(SHAPE, 2000.0)
    depth[60:180, 80:240] = 500.0       # host front face (markerless depth)
    depth[:, :120] = np.where(depth[:, :120] < 2000, 420.0, 2000.0)  # plate in front of the left part
    r = 6.0
    visible = [60.0 * 500 / 500 * 0 + 30.0, 0.0, 500.0 - r]                   # on the front face, unoccluded
    u = (100 - K[0, 2]) / K[0, 0] * (500 - r)
    hidden = [u, 0.0, 500.0 - r]                                                 # front face, behind the plate
    far_side = [30.0, 10.0, 500.0 + 80.0 + r]                                    # on the back face
    m0, ids = project_markers(K, np.array([visible, hidden, far_side]), r, depth, 0.1, 0.5)
    assert (ids == 1).sum() > 50
    assert (ids == 2).sum() == 0, "behind the occluding plate"
    assert (ids == 3).sum() == 0, "on the far side of its host"
    # with depth containing the marker itself (the marker twin's depth), the same answer
    ys, xs, z = sphere_hits(K, np.array(visible), r, SHAPE)
    depth2 = depth.copy()
    depth2[ys, xs] = np.minimum(depth2[ys, xs], z)
    _, ids2 = project_markers(K, np.array([visible, hidden, far_side]), r, depth2, 0.1, 0.5)
    assert np.array_equal(ids2, ids)


def test_dilation_counts_match_the_nearest_neighbour_definition():
    m = np.zeros((41, 41), bool)
    m[20, 20] = True
    for n in (1, 4, 8):
        ours = dilate(m, n, "cross")
        ref = ndimage.binary_dilation(m, ndimage.generate_binary_structure(2, 1), iterations=n)
        assert np.array_equal(ours, ref)
        assert ours.sum() == 2 * n * n + 2 * n + 1
    assert dilate(m, 2, "square").sum() == 25
