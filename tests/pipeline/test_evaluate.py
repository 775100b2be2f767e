"""Mesh error measures against known answers: Chamfer, accuracy, completeness, crop and visibility."""
from __future__ import annotations


import numpy as np
import pytest

from pipeline.evaluate import mesh_errors, sample_surface, visible_from_cameras
from vision.geometry import look_at
from tests.stages.mesh.meshes import plane, sphere


def test_a_mesh_against_itself_has_zero_error():
    v, f = sphere(0.3, 40, (1e4, 2e4, -3e3))  # far from the origin as well
    e = mesh_errors(v, f, v, f, samples=50_000)
    assert e["chamfer"] < 1e-5 * 0.6 and e["fscore"] == 1.0, e


def test_concentric_spheres_have_chamfer_equal_to_the_gap():
    d = 0.02
    v, f = sphere(1.0, 80)
    e = mesh_errors(v * (1 + d), f, v, f, samples=50_000, threshold=0.05)
    assert abs(e["chamfer"] - d) < 0.05 * d, e
    assert e["fscore"] == 1.0
    e = mesh_errors(v * (1 + d), f, v, f, samples=50_000, threshold=0.01)
    assert e["fscore"] == 0.0


def test_a_plane_shifted_by_d_has_accuracy_d_and_a_point_reference_works():
    v, f = plane()
    d = 0.05
    e = mesh_errors(v + [0, 0, d], f, v, f, samples=50_000, threshold=0.1)
    assert abs(e["accuracy_median"] - d) < 1e-4 and abs(e["chamfer"] - d) < 0.02 * d, e
    cloud = sample_surface(v, f, 200_000, seed=3)  # a reference given as points, like reference.ply
    e = mesh_errors(v + [0, 0, d], f, cloud, None, samples=50_000, threshold=0.1)
    assert abs(e["accuracy_median"] - d) < 0.01, e


def test_crop_to_the_reference_box_leaves_out_the_table_but_not_a_misplaced_object():
    """A reference cloud of the object alone: the table around it must not count against accuracy, and
    the share left out is reported; an object that is off by d inside the box is still measured."""
    sv, sf = sphere(0.5, 60, (0, 0, 0.5))
    pv, pf = plane(size=10.0, n=20, z=0.0)
    v = np.concatenate([sv, pv])
    f = np.concatenate([sf, pf + len(sv)])
    cloud = sample_surface(sv, sf, 100_000, seed=5)
    uncropped = mesh_errors(v, f, cloud, None, samples=100_000, threshold=0.02)
    assert uncropped["accuracy_mean"] > 1.0 and "mesh_outside_crop_fraction" not in uncropped
    cropped = mesh_errors(v, f, cloud, None, samples=100_000, threshold=0.02, crop_margin=0.05)
    area_sphere, area_plane = 4 * np.pi * 0.25, 100.0
    # what stays is the sphere and the plane inside the grown box (1.17 x 1.17 around the sphere)
    inside_plane = (1.0 + 2 * 0.05 * np.sqrt(3)) ** 2
    expected_out = (area_plane - inside_plane) / (area_plane + area_sphere)
    assert cropped["mesh_outside_crop_fraction"] == pytest.approx(expected_out, abs=0.01), cropped
    assert cropped["accuracy_mean"] < 0.1 and cropped["completeness_mean"] < 0.01
    centre = np.array([0, 0, 0.5])
    grown = centre + (sv - centre) * 1.1  # every point 0.05 off, still inside the grown box
    off = mesh_errors(grown, sf, cloud, None, samples=50_000, threshold=0.02, crop_margin=0.05)
    assert abs(off["accuracy_median"] - 0.05) < 0.005 and off["fscore"] < 0.05, off
    assert off["mesh_outside_crop_fraction"] == 0.0


def test_only_the_observed_part_of_a_reference_counts_for_completeness():
    v, f = sphere(0.5, 40)
    cam = look_at([0, 0, 3.0], [0, 0, 0], up=(0, 1, 0))
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    pts = sample_surface(v, f, 20_000)
    seen = visible_from_cameras(pts, v, f, [{"K": K, "c2w": cam, "width": 320, "height": 240}])
    # a camera at distance 3 sees a sphere of radius 0.5 down to its limb at z = r^2 / 3
    limb = 0.5 ** 2 / 3
    assert np.all(pts[seen][:, 2] > limb - 0.02) and np.all(pts[~seen][:, 2] < limb + 0.02)
    assert abs(seen.mean() - (1 - 0.5 / 3) / 2) < 0.01
