"""Metric scale from ArUco markers and from a known distance between two pixel points."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vision.geometry import fit_plane, umeyama_sim3
from stages.mesh.scale import marker_scale, triangulate_markers


def test_aruco_markers_give_the_metric_scale(turntable_run, turntable):
    """SfM without poses: the markers' triangulated side gives metres per SfM unit within 2 %."""
    from vision.cameras import load_transforms_json

    ws, _ = turntable_run
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    markers = triangulate_markers(cams, ws / "rays" / "images", "DICT_4X4_50", 2)
    assert sorted(markers) == [7, 23]
    metres_per_unit, info = marker_scale(markers, 0.05)
    truth = {Path(fr.name).name: fr.c2w[:3, 3] for fr in load_transforms_json(turntable / "transforms.json")}
    names = [c["name"] for c in cams if c["name"] in truth]
    s, _, _ = umeyama_sim3(np.stack([np.asarray(c["c2w_world"])[:3, 3] for c in cams if c["name"] in truth]),
                           np.stack([truth[n] for n in names]))
    assert abs(metres_per_unit / s - 1) < 0.02, (metres_per_unit, s)
    assert info["side_cv"] < 0.02
    # both markers lie in one plane (the ground, z = 0 in the truth)
    _, _, rms = fit_plane(np.concatenate([m["corners"] for m in markers.values()]))
    assert rms * s < 0.0005


def test_known_distance_between_two_pixel_points_gives_the_metric_scale(turntable_run, turntable):
    """Two corners of the frame clicked in two photos each (here: projected from the truth): their
    triangulated distance in the SfM frame against the true 120 mm is the metric scale, within 1 %."""
    from vision.cameras import load_transforms_json
    from vision.geometry import project
    from stages.mesh.scale import known_distance_points_world

    ws, _ = turntable_run
    truth = {Path(f.name).name: f for f in load_transforms_json(turntable / "transforms.json")}
    corners = np.array([[-0.06, -0.045, 0.045], [0.06, -0.045, 0.045]])  # top edge, 120 mm long
    points = []
    for c in corners:
        obs = []
        for name in ("0002.jpg", "0003.jpg", "0004.jpg"):
            f = truth[name]
            uv = project(c[None], f.K, f.c2w)[0][0]
            assert 0 < uv[0] < f.width and 0 < uv[1] < f.height
            obs.append([name, float(uv[0]), float(uv[1])])
        points.append(obs)
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    pts = known_distance_points_world(points, ws / "sfm", cams)
    assert all(p["reprojection_px"] < 1.0 for p in pts)
    metres_per_unit = 0.120 / float(np.linalg.norm(pts[0]["xyz"] - pts[1]["xyz"]))
    by = {c["name"]: np.asarray(c["c2w_world"])[:3, 3] for c in cams}
    common = sorted(set(by) & set(truth))
    s, _, _ = umeyama_sim3(np.stack([by[n] for n in common]), np.stack([truth[n].c2w[:3, 3] for n in common]))
    assert abs(metres_per_unit / s - 1) < 0.01, metres_per_unit / s
    with pytest.raises(Exception, match="nope.jpg is not among the registered photos"):
        known_distance_points_world([[["nope.jpg", 1, 1], ["0002.jpg", 1, 1]], points[1]], ws / "sfm", cams)
