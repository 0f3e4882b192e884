"""The ground-truth mesh rasterizer: coverage, occlusion, anti-aliasing, perspective."""

import numpy as np
import pytest

from avatarkit.data.synth.mesh_raster import interpolate, rasterize, render_rgba

W = H = 16
K = np.array([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])  # 1 m in front, 1 unit = 16 px
EYE = np.eye(4)


def _triangle_at(pixels: np.ndarray, depth: float) -> np.ndarray:
    """World points (camera frame = world) that project to the given pixel coordinates."""
    x = (pixels[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, np.full(len(pixels), depth)], -1)


def test_known_triangle_covers_known_pixels():
    # Right triangle with its legs on pixel boundaries: pixel (i, j) is drawn iff its
    # centre (j + .5, i + .5) lies inside (centres on the hypotenuse count).
    verts = _triangle_at(np.array([[2.0, 2.0], [10.0, 2.0], [2.0, 10.0]]), 2.0)
    frags = rasterize(verts, np.array([[0, 1, 2]]), K, EYE, W, H)
    i, j = np.mgrid[0:H, 0:W]
    expected = (j >= 2) & (i >= 2) & ((j + 0.5 - 2) + (i + 0.5 - 2) <= 8)
    np.testing.assert_array_equal(frags.face >= 0, expected)
    np.testing.assert_allclose(frags.depth[expected], 2.0, rtol=1e-6)


def test_front_triangle_occludes_back_one_in_either_order():
    px = np.array([[1.0, 1.0], [15.0, 1.0], [1.0, 15.0]])
    verts = np.concatenate([_triangle_at(px, 3.0), _triangle_at(px, 1.5)])
    for faces, front in ((np.array([[0, 1, 2], [3, 4, 5]]), 1), (np.array([[3, 4, 5], [0, 1, 2]]), 0)):
        frags = rasterize(verts, faces, K, EYE, W, H)
        hit = frags.face >= 0
        assert hit.sum() > 50
        assert (frags.face[hit] == front).all()
        np.testing.assert_allclose(frags.depth[hit], 1.5, rtol=1e-6)


def test_alpha_at_an_edge_is_fractional_and_matches_the_covered_area():
    # A square whose left edge runs through the middle of pixel column 4.
    px = np.array([[4.5, 2.0], [12.0, 2.0], [12.0, 12.0], [4.5, 12.0]])
    verts = _triangle_at(px, 2.0)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    rgba = render_rgba(verts, faces, K, EYE, W, H, lambda fr: np.ones((*fr.face.shape, 3), np.float32), supersample=4)
    alpha = rgba[..., 3]
    np.testing.assert_allclose(alpha[5, 4], 0.5, atol=1e-6)
    np.testing.assert_allclose(alpha[5, 6], 1.0)
    assert alpha[5, 3] == 0.0 and alpha[1, 8] == 0.0
    np.testing.assert_allclose(alpha.sum(), 7.5 * 10, atol=1e-4)
    np.testing.assert_allclose(rgba[..., :3][alpha > 0], 1.0, atol=1e-6)  # straight, not premultiplied


def test_barycentrics_are_perspective_correct():
    # A slanted triangle: interpolating world positions must give points on each pixel's ray.
    verts = np.array([[-0.4, -0.4, 1.0], [0.5, -0.3, 3.0], [-0.2, 0.5, 2.0]])
    faces = np.array([[0, 1, 2]])
    frags = rasterize(verts, faces, K, EYE, W, H)
    hit = frags.face >= 0
    points = interpolate(frags, faces, verts)[hit]  # [N, 3]
    i, j = np.nonzero(hit)
    proj = points @ K.T
    np.testing.assert_allclose(proj[:, 0] / proj[:, 2], j + 0.5, atol=1e-4)
    np.testing.assert_allclose(proj[:, 1] / proj[:, 2], i + 0.5, atol=1e-4)
    np.testing.assert_allclose(points[:, 2], frags.depth[hit], rtol=1e-5)


@pytest.mark.parametrize("winding", [[0, 1, 2], [0, 2, 1]])
def test_both_windings_are_drawn_and_points_behind_the_camera_are_not(winding):
    verts = _triangle_at(np.array([[2.0, 2.0], [12.0, 2.0], [2.0, 12.0]]), 2.0)
    assert (rasterize(verts, np.array([winding]), K, EYE, W, H).face >= 0).any()
    behind = verts * np.array([1, 1, -1])
    assert (rasterize(behind, np.array([winding]), K, EYE, W, H).face < 0).all()
