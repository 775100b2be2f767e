"""Texture-atlas math (vision.texture) against cases whose answer is known."""
import numpy as np
import pytest

from vision import texture as tex


def test_two_triangles_cover_the_square_once():
    # the unit square split on its diagonal: every texel centre belongs to exactly one face
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    face, bary, inside = tex.rasterize_uv(uv, 32, count_inside=True)
    assert (face >= 0).all()
    assert inside.max() == 1
    np.testing.assert_allclose(bary.sum(-1), 1.0, atol=1e-6)
    # the barycentric mix of the corners gives back each texel's own centre
    u, v = tex.texel_uv(32)
    uu, vv = np.meshgrid(u, v)
    back = np.einsum("ijk,ijkc->ijc", bary, uv[face])
    np.testing.assert_allclose(back[..., 0], uu, atol=1e-5)
    np.testing.assert_allclose(back[..., 1], vv, atol=1e-5)


def test_row_zero_is_the_top_of_the_atlas():
    # a triangle in the top half of UV space (v > 0.5) lands in the image's upper rows
    uv = np.array([[[0.0, 0.6], [1.0, 0.6], [0.5, 1.0]]])
    face, _ = tex.rasterize_uv(uv, 16)
    rows = np.nonzero((face >= 0).any(1))[0]
    assert rows.max() < 8


def test_overlapping_charts_are_counted():
    uv = np.array([[[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]]], float)
    _, _, inside = tex.rasterize_uv(uv, 16, count_inside=True)
    assert inside.max() == 2


def test_degenerate_face_covers_nothing():
    uv = np.array([[[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]])
    face, _ = tex.rasterize_uv(uv, 16)
    assert (face < 0).all()


def test_view_weight_is_pixels_per_unit_area():
    # a surface patch facing a camera at distance 2 with f = 100: (100 / 2)^2 pixels per unit area
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    c2w = np.eye(4)
    p = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    n = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    w, uv = tex.view_weight(p, n, K, c2w, 100, 100)
    assert w[0] == pytest.approx(2500.0)
    assert w[1] == 0.0  # faces away
    assert w[2] == 0.0  # behind the camera
    np.testing.assert_allclose(uv[0], [50.0, 50.0])
    # turned by 60 degrees: half the pixels
    n60 = np.array([[np.sin(np.pi / 3), 0.0, -np.cos(np.pi / 3)]])
    w60, _ = tex.view_weight(p[:1], n60, K, c2w, 100, 100)
    assert w60[0] == pytest.approx(1250.0, rel=1e-6)


def test_exposure_gains_recover_a_darker_view():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.2, 0.8, (500, 3))
    gains_true = np.array([1.0, 0.5, 1.25])
    # each view sees its own part of the points, overlapping the others
    idx = [np.arange(0, 400), np.arange(100, 500), np.arange(50, 450)]
    samples = [(i, np.ones(len(i)), truth[i] * g) for i, g in zip(idx, gains_true)]
    gains = tex.exposure_gains(samples, 500)
    # after the gains every view agrees, up to one common factor
    np.testing.assert_allclose(gains * gains_true, (gains * gains_true)[0], rtol=1e-9)
    assert np.exp(np.mean(np.log(gains))) == pytest.approx(1.0)
    colour, seen = tex.blend_views(samples, 500, gains)
    assert seen.all()
    np.testing.assert_allclose(colour, truth * (gains * gains_true)[0], rtol=1e-9)


def test_blend_views_weights_and_unseen_points():
    samples = [(np.array([0, 1]), np.array([1.0, 3.0]), np.array([[0.0] * 3, [1.0] * 3])),
               (np.array([1]), np.array([1.0]), np.array([[0.0] * 3]))]
    colour, seen = tex.blend_views(samples, 3)
    np.testing.assert_array_equal(seen, [True, True, False])
    np.testing.assert_allclose(colour[1], 0.75)
    np.testing.assert_allclose(colour[2], 0.0)


def test_unseen_faces_take_their_neighbours_colour():
    # a strip of 5 faces, only the two ends seen
    tris = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4], [4, 5, 6]])
    adj = tex.face_adjacency(tris)
    colour = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 1.0]])
    seen = np.array([True, False, False, False, True])
    out = tex.fill_unseen_faces(colour, seen, adj)
    np.testing.assert_allclose(out[1], [1, 0, 0])
    np.testing.assert_allclose(out[3], [0, 0, 1])
    np.testing.assert_allclose(out[2], [0.5, 0, 0.5])
    np.testing.assert_allclose(out[[0, 4]], colour[[0, 4]])


def test_dilation_fills_the_gutter_with_the_nearest_texel():
    atlas = np.zeros((8, 8, 3))
    filled = np.zeros((8, 8), bool)
    atlas[1, 1] = [1, 0, 0]
    atlas[6, 6] = [0, 1, 0]
    filled[1, 1] = filled[6, 6] = True
    out = tex.dilate_atlas(atlas, filled)
    np.testing.assert_allclose(out[0, 0], [1, 0, 0])
    np.testing.assert_allclose(out[7, 7], [0, 1, 0])
    np.testing.assert_allclose(out[1, 1], [1, 0, 0])


def test_atlas_lookup_is_bilinear():
    atlas = np.zeros((2, 2, 1))
    atlas[0, 0] = atlas[1, 1] = 1.0  # row 0 is v near 1
    assert tex.sample_atlas(atlas, np.array([[0.25, 0.75]]))[0, 0] == pytest.approx(1.0)
    assert tex.sample_atlas(atlas, np.array([[0.5, 0.5]]))[0, 0] == pytest.approx(0.5)
    assert tex.sample_atlas(atlas, np.array([[0.75, 0.75]]))[0, 0] == pytest.approx(0.0)
