"""The levelling frame: the marker plane refined by the ground points, the ground from a flat open rim."""
from __future__ import annotations


import numpy as np

from tests.stages.mesh.meshes import frame_seen_from_above


def test_the_marker_plane_is_refined_by_the_points_on_the_ground():
    """A rough ground (0.8 units low and 1 deg off, as a few marker corners give it) refined by noisy
    points on the true ground, beside an object's walls and top and stray points: the plane comes back
    to a tenth of the points' noise; with too few points, or none near the rough plane, it is refused."""
    from scipy.spatial.transform import Rotation

    from stages.mesh.ground import refine_ground_plane

    rng = np.random.default_rng(4)
    R = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    t = np.array([5.0, -3.0, 2.0])
    r, a = rng.uniform(70, 200, 3000), rng.uniform(0, 2 * np.pi, 3000)
    ground = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(0, 0.4, 3000)]
    wall = np.c_[rng.uniform(-60, 60, 800), np.full(800, 45.0), rng.uniform(0, 45, 800)]  # a side, down to the ground
    top = np.c_[rng.uniform(-60, 60, 800), rng.uniform(-45, 45, 800), np.full(800, 45.0)]
    stray = rng.uniform(-200, 200, (150, 3))
    pts = np.vstack([ground, wall, top, stray]) @ R.T + t
    up = R[:, 2]
    tilt = Rotation.from_rotvec(np.radians(1.0) * R[:, 0]).as_matrix()
    rough_origin, rough_normal = t - 0.8 * up + R[:, 0] * 30, tilt @ up

    found = refine_ground_plane(rough_origin, rough_normal, pts, band=3.0)
    assert found is not None
    origin, normal, info = found
    assert np.degrees(np.arccos(min(1.0, float(normal @ up)))) < 0.05, info
    assert abs(float((origin - t) @ up)) < 0.04, info  # 0.4 noise, ~2500 points
    assert abs(info["shift"] - 0.8) < 0.1 and info["points"] > 2000
    assert refine_ground_plane(rough_origin, rough_normal, pts[:3000:40], band=3.0) is None  # 75 points
    assert refine_ground_plane(rough_origin + 10 * up, rough_normal, pts, band=3.0) is None  # the ground is not near it


def test_the_ground_is_read_from_a_flat_open_rim_when_no_marker_gives_it():
    """The sample's frame tilted and moved: its open underside's rim gives the ground plane back (the
    largest rim, flat, every camera above); a camera below it, or a rim that is not flat, gives none."""
    from scipy.spatial.transform import Rotation

    from stages.mesh.ground import rim_plane

    v, f, _ = frame_seen_from_above()
    R = Rotation.from_euler("xyz", [25, -10, 40], degrees=True).as_matrix()
    t = np.array([3.0, -2.0, 1.5])
    vw = v @ R.T + t
    up_true = R[:, 2]
    ring = np.array([[0.3 * np.cos(a), 0.3 * np.sin(a), 0.25] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    cams = ring @ R.T + t
    found = rim_plane(vw, f, cams, voxel=0.001)
    assert found is not None
    origin, up, _, info = found
    assert np.degrees(np.arccos(np.clip(np.dot(up, up_true), -1, 1))) < 0.1, info
    assert abs(np.dot(origin - t, up_true)) < 1e-5  # on the true ground (the rim is exact here)
    assert info["cameras_below"] == 0 and info["rim_extent_rel"] > 0.9

    below = np.vstack([cams, (np.array([0.0, 0.0, -0.2]) @ R.T + t)[None]])
    assert rim_plane(vw, f, below, voxel=0.001) is None  # the underside was seen: no ground to close onto
    bumpy = vw.copy()
    on_rim = np.abs(v[:, 2]) < 1e-9
    bumpy[on_rim] += up_true * 0.004 * np.sin(v[on_rim, 0] * 200)[:, None]  # a rim 4 voxels up and down
    assert rim_plane(bumpy, f, cams, voxel=0.001) is None
