"""View selection for the per-view stages (vision/view_selection.py): a dense ring is thinned, a view
that alone sees part of the object box is never dropped."""
from __future__ import annotations

import numpy as np

from vision.geometry import look_at
from vision.view_selection import select_views, surface_samples, visibility

BOX = np.array([[-0.5, -0.5, -0.3], [0.5, 0.5, 0.3]])


def _cam(eye, target=(0, 0, 0), size=(320, 240), f=300.0, up=(0, 0, 1)):
    K = [[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]]
    return {"K": K, "c2w": look_at(np.asarray(eye, float), np.asarray(target, float), up).tolist(),
            "width": size[0], "height": size[1]}


def _ring(n, radius=3.0, elevation_deg=30.0, phase=0.0):
    e = np.radians(elevation_deg)
    return [_cam([radius * np.cos(a) * np.cos(e), radius * np.sin(a) * np.cos(e), radius * np.sin(e)])
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False) + phase]


def _alone(cams):
    """Indices of views that are the only one to see some sampled surface point."""
    pts, normals = surface_samples(BOX)
    seen, _ = visibility(cams, pts, normals)
    only = seen[:, seen.sum(0) == 1]
    return set(np.nonzero(only.any(1))[0].tolist())


def test_a_dense_ring_is_thinned_and_every_seen_point_keeps_its_views():
    """Rings of 24 to 192 views: each part of the surface asks for 3 directions 10 deg apart, so the
    views kept stop growing with the ring (measured 24, 24, 27, 28), spread around it; every surface point
    some view sees is seen by a kept one, and almost all by 3 (a point near where the ring stops seeing
    it may have fewer distinct directions to give)."""
    kept = {}
    for n in (24, 48, 96, 192):
        cams = _ring(n)
        keep, info = select_views(cams, BOX, per_point=3, min_angle_deg=10.0)
        kept[n] = len(keep)
        pts, normals = surface_samples(BOX)
        seen, _ = visibility(cams, pts, normals)
        assert seen[keep][:, seen.any(0)].any(0).all()
        assert info["surface_points_short"] <= 0.03 * info["surface_points"], info
    assert kept[192] <= 32 and kept[192] < 1.5 * kept[48], kept
    cams = _ring(48)
    keep, _ = select_views(cams, BOX, per_point=3, min_angle_deg=10.0)
    az = np.sort(np.degrees(np.arctan2([np.asarray(cams[i]["c2w"])[1, 3] for i in keep],
                                       [np.asarray(cams[i]["c2w"])[0, 3] for i in keep])) % 360)
    assert np.max(np.diff(np.r_[az, az[0] + 360])) <= 90  # no quarter of the ring is left out


def test_a_view_that_alone_sees_part_of_the_box_is_never_dropped():
    """A ring high above sees the top and the sides; one camera below sees the underside, and one close
    narrow camera sees a patch near one corner that the ring looks at only at grazing angles. Both are
    kept, whatever the other views, and so is every view that is the only one to see some point."""
    ring = _ring(36, elevation_deg=55.0)
    below = _cam([0.2, 0.1, -3.0], up=(1, 0, 0))
    corner = _cam([0.45, 0.45, -0.9], target=(0.4, 0.4, -0.3), f=900.0, up=(1, 0, 0))
    cams = ring + [below, corner] + _ring(36, elevation_deg=55.0, phase=0.01)  # near-duplicates too
    alone = _alone(cams)
    assert len(cams) - 2 - 36 in alone or 36 in alone  # the camera below is alone on the underside
    keep, info = select_views(cams, BOX, per_point=3)
    assert alone <= set(keep), (alone, keep)
    assert 36 in keep and 37 in keep
    assert len(keep) < len(cams) // 2
