"""The automatic masks' maths: box outlines, the support plane, the visual hull, GrabCut from seeds."""
import numpy as np
import pytest

from vision import segmentation as seg
from vision.geometry import look_at


def _camera(eye, target=(0.0, 0.0, 0.0), f=200.0, W=160, H=120):
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return K, look_at(np.asarray(eye, float), np.asarray(target, float)), H, W


def _ring(n=8, radius=2.0, height=1.0):
    return [_camera((radius * np.cos(a), radius * np.sin(a), height)) for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def test_box_outline_is_where_rays_meet_the_box():
    K, c2w, H, W = _camera((1.5, -1.0, 0.8))
    lo, hi = np.array([-0.2, -0.3, -0.1]), np.array([0.25, 0.2, 0.3])
    outline = seg.box_silhouette(K, c2w, H, W, lo, hi)
    # brute force: every pixel centre's ray against the box (slab test)
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    hit = np.minimum(t1, t2).max(-1) <= np.maximum(t1, t2).min(-1)
    assert hit.sum() > 500
    # the outline is the convex hull of the corners, drawn on the pixel grid: it differs only on its edge
    assert seg.iou(outline, hit) > 0.97
    # a box around the camera (a corner behind it): every pixel may see it
    assert seg.box_silhouette(K, c2w, H, W, o - 0.5, o + 0.5).all()


def test_support_plane_is_found_under_an_object_and_not_on_its_face():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-1, 1, (3000, 2)), rng.normal(0, 0.002, 3000)]
    cube = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.4], (1500, 3))
    cams = np.array([c2w[:3, 3] for _, c2w, _, _ in _ring()])
    plane = seg.support_plane(np.r_[ground, cube], cams, tolerance=0.02)
    assert plane is not None
    n, off, sigma = plane
    assert abs(n @ [0, 0, 1.0]) > 0.999 and n[2] > 0  # towards the cameras
    assert abs(off) < 2e-3 and 0.001 < sigma < 0.004  # the ground's own spread, not the RANSAC tolerance
    # a box's side face, seen by cameras on both sides of its plane: not a support
    face = np.c_[rng.uniform(-0.2, 0.2, (3000, 2)), np.zeros(3000)]
    body = rng.uniform([-0.2, -0.2, -0.4], [0.2, 0.2, 0.4], (1500, 3))
    around = np.r_[cams, cams * [1, 1, -1]]
    assert seg.support_plane(np.r_[face, body], around, tolerance=0.02) is None
    # no dominant plane at all
    assert seg.support_plane(rng.uniform(-1, 1, (2000, 3)), cams, tolerance=0.02) is None


def test_visual_hull_of_a_sphere_holds_it_and_its_outline_matches():
    views = _ring(8) + [_camera((0.0, 0.3, 2.5))]
    r = 0.4
    masks = []
    for K, c2w, H, W in views:
        j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        d = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j)], -1) @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = c2w[:3, 3]
        b = d @ o
        masks.append(b * b - (o @ o - r * r) >= 0)
    centres, voxel = seg.carve_hull(masks, [v[0] for v in views], [v[1] for v in views], [-1, -1, -1], [1, 1, 1], 48)
    assert np.linalg.norm(centres, axis=1).max() < r * 1.3  # a hull of 9 views is a little larger than the sphere
    axis = -1 + (np.arange(48) + 0.5) * voxel[0]
    lattice = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inner = {tuple(p) for p in np.round(lattice[np.linalg.norm(lattice, axis=1) < r * 0.95], 6)}
    assert inner <= {tuple(p) for p in np.round(centres, 6)}  # and holds all of it
    for (K, c2w, H, W), m in zip(views, masks):
        assert seg.iou(seg.hull_silhouette(centres, voxel, K, c2w, H, W), m) > 0.85


def test_grabcut_separates_a_textured_disk_from_a_flat_background_from_a_few_seeds():
    rng = np.random.default_rng(1)
    H, W = 120, 160
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    truth = (j - 80) ** 2 + (i - 60) ** 2 < 35 ** 2
    grey = np.where(truth, rng.uniform(0.05, 0.35, (H, W)), 0.12 + rng.normal(0, 0.005, (H, W)))
    bgr = np.repeat((np.clip(grey, 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
    f = seg.feature_image(bgr)
    assert f.shape == (H, W, 3) and f.dtype == np.uint8
    # the disk is dark like its background: only local contrast and sharpness tell them apart
    assert f[truth, 1].mean() > 3 * f[~truth, 1].mean()
    outline = np.zeros((H, W), bool)
    outline[10:110, 20:140] = True
    obj = np.zeros((H, W), bool)
    obj[rng.integers(45, 75, 40), rng.integers(65, 95, 40)] = True
    labels = seg.seed_labels(outline, obj, np.zeros((H, W), bool), probable_radius_px=4)
    m = seg.grabcut(f, labels, 5)
    assert seg.iou(m, truth) > 0.9
    # deterministic
    assert np.array_equal(m, seg.grabcut(f, labels, 5))
    # a colour photo is modelled as it is
    colour = bgr.copy()
    colour[..., 2] //= 2
    assert np.array_equal(seg.feature_image(colour), colour)


def test_dense_members_keep_the_surface_and_drop_strays():
    rng = np.random.default_rng(2)
    surface = rng.normal(0, 0.05, (5000, 3)) * [1, 1, 0.1]
    strays = rng.uniform(-1, 1, (200, 3))
    keep = seg.dense_members(np.r_[surface, strays], [-1, -1, -1], [1, 1, 1], 32, 0.1)
    assert keep[:5000].mean() > 0.9 and keep[5000:].mean() < 0.1


@pytest.mark.parametrize("a,b,expected", [((0, 10), (5, 15), 5 / 15), ((0, 0), (0, 0), 1.0)])
def test_iou(a, b, expected):
    x, y = np.zeros(20, bool), np.zeros(20, bool)
    x[a[0]:a[1]], y[b[0]:b[1]] = True, True
    assert seg.iou(x, y) == pytest.approx(expected)
