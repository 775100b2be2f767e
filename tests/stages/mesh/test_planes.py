"""Planes found, squared, refitted to the points and snapped, again after the re-extraction."""
from __future__ import annotations


import numpy as np
import open3d as o3d
import pytest

from stages.mesh.export import mesh_measures
from tests.stages.mesh.meshes import box_with_hole


def test_planes_of_a_noisy_box_with_a_hole_come_back_and_flattening_puts_it_on_them():
    """Ten planes (six outer faces, four hole walls) under 0.15 of noise: all found, each offset to
    0.1 (measured: 0.08 at most, a hole wall), and the flattened vertices' distance from the true surface
    0.15 -> 0.010 RMS (bound 0.02; edge and corner vertices go onto the planes' intersections: max 0.06)."""
    from stages.mesh.planes.snap import flatten_mesh

    v, f, sdf = box_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    noisy = v + np.asarray(m.vertex_normals) * np.random.default_rng(0).normal(0, 0.15, len(v))[:, None]
    area = mesh_measures(v, f)["area"]
    fv, ff, _, info = flatten_mesh(noisy, f, np.full_like(v, 0.5), 1.0, 30.0, 0.01 * area)
    found = sorted((int(np.argmax(np.abs(p["normal"]))), abs(p["offset"])) for p in info["planes"])
    truth = sorted([(0, 0), (0, 60), (0, 20), (0, 40), (1, 0), (1, 40), (1, 12), (1, 28), (2, 0), (2, 20)])
    assert [a for a, _ in found] == [a for a, _ in truth]
    assert np.abs(np.array([d for _, d in found]) - np.array([d for _, d in truth])).max() < 0.1, found
    assert np.sqrt(np.mean(sdf(noisy) ** 2)) > 0.14
    assert np.sqrt(np.mean(sdf(fv) ** 2)) < 0.02 and np.abs(sdf(fv)).max() < 0.1
    assert all(p["rms_before"] > 0.1 and p["rms_after_snap"] < 0.03 for p in info["planes"])
    assert mesh_measures(fv, ff)["watertight"]


def test_near_upright_planes_are_squared_to_the_ground_and_a_real_draft_is_left():
    """The box with a hole sheared so that its x faces lean 0.6 deg and its y faces 0.4 deg (about
    mid-height, z = 10), as the sample's fused box sides leaned 0.26-0.87 deg: with square_deg = 1 every
    plane comes back upright or level (turned 0.6 / 0.4 deg), and the flattened vertices sit on the
    unsheared box (RMS measured 0.001, bound 0.01; without squaring the lean leaves 0.039, bound 0.03). Sheared 3 deg,
    a draft beyond the threshold, the x faces keep their lean."""
    from stages.mesh.planes.snap import flatten_mesh

    v, f, sdf = box_with_hole()
    area = mesh_measures(v, f)["area"]

    def sheared(deg_x, deg_y):
        w = v.copy()
        w[:, 0] += np.tan(np.radians(deg_x)) * (v[:, 2] - 10)
        w[:, 1] += np.tan(np.radians(deg_y)) * (v[:, 2] - 10)
        return w

    lean = sheared(0.6, -0.4)
    fv, ff, _, info = flatten_mesh(lean, f, np.full_like(v, 0.5), 1.0, 30.0, 0.01 * area, square_deg=1.0)
    assert len(info["planes"]) == 10
    for p in info["planes"]:
        n = np.abs(np.asarray(p["normal"]))
        axis = int(np.argmax(n))
        assert np.sort(n)[:2].max() == 0.0, p["normal"]
        assert p["squared_deg"] == pytest.approx({0: 0.6, 1: 0.4, 2: 0.0}[axis], abs=0.05), (axis, p["squared_deg"])
    assert np.sqrt(np.mean(sdf(fv) ** 2)) < 0.01
    fv0, _, _, info0 = flatten_mesh(lean, f, np.full_like(v, 0.5), 1.0, 30.0, 0.01 * area)
    assert np.sqrt(np.mean(sdf(fv0) ** 2)) > 0.03 and all(p["squared_deg"] == 0.0 for p in info0["planes"])

    _, _, _, draft = flatten_mesh(sheared(3.0, 0.0), f, np.full_like(v, 0.5), 1.0, 30.0, 0.01 * area, square_deg=1.0)
    x_faces = [p for p in draft["planes"] if abs(p["normal"][0]) > 0.9]
    assert len(x_faces) == 4 and all(p["squared_deg"] == 0.0 and abs(p["normal"][2]) > 0.04 for p in x_faces)


def test_planes_refitted_to_the_points_on_them_undo_the_fused_surfaces_inward_offset():
    """The box with a hole as a fused surface gives it, 0.3 inside the true one (sdf = -0.3), and
    points on its outer faces only (noise 0.05; none in the hole): each outer face's plane moves onto
    its points (offset at the face's centre measured 0.009 at most, bound 0.03), the hole walls, without points, keep
    the mesh's own plane (0.3 off), and the outer faces' vertices end at RMS 0.004 from the truth
    (bound 0.03) where the mesh's own planes leave 0.3."""
    from skimage.measure import marching_cubes

    from stages.mesh.planes.snap import flatten_mesh

    v0, f0, sdf = box_with_hole()
    axes = [np.arange(-5, n, 1.0) for n in (66, 46, 26)]
    v, f, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)) + 0.3, 0.0, spacing=(1.0,) * 3)
    v, f = v - 5.0, f.astype(np.int64)
    outer = np.min(np.abs(np.c_[v0, v0 - [60, 40, 20]]), 1) < 1e-6
    outer &= ~((v0[:, 0] > 19) & (v0[:, 0] < 41) & (v0[:, 1] > 11) & (v0[:, 1] < 29))
    rng = np.random.default_rng(0)
    pts = v0[outer][::3] + rng.normal(0, 0.05, (len(v0[outer][::3]), 3))
    area = mesh_measures(v, f)["area"]
    kw = dict(tol=1.0, max_angle_deg=30.0, min_area=0.01 * area)
    fv_own, ff_own, _, own = flatten_mesh(v, f, np.full_like(v, 0.5), **kw)
    fv, ff, _, info = flatten_mesh(v, f, np.full_like(v, 0.5), **kw, points=pts, points_band=3.0)
    assert len(info["planes"]) == 10
    hole = [p for p in info["planes"] if 15 < np.mean(p["box"], 0)[0] < 45 and 8 < np.mean(p["box"], 0)[1] < 32
            and abs(p["normal"][2]) < 0.5]
    assert len(hole) == 4 and all(p["from_points"] is None for p in hole)
    for p in info["planes"]:
        axis = int(np.argmax(np.abs(p["normal"])))
        true_offsets = {0: (0, 60, 20, 40), 1: (0, 40, 12, 28), 2: (0, 20)}[axis]
        c = np.mean(p["box"], 0)
        on_plane = c - (np.asarray(p["normal"]) @ c - p["offset"]) * np.asarray(p["normal"])  # at the face, not the origin
        err = min(abs(on_plane[axis] - t) for t in true_offsets)
        if p["from_points"] is None:
            assert abs(err - 0.3) < 0.05, p
        else:
            assert err < 0.03 and abs(abs(p["from_points"]["shift"]) - 0.3) < 0.05 and p["from_points"]["points"] >= 30, p
    on_outer = np.min(np.abs(np.c_[fv, fv - [60, 40, 20]]), 1) < 0.6
    on_outer &= ~((fv[:, 0] > 18) & (fv[:, 0] < 42) & (fv[:, 1] > 10) & (fv[:, 1] < 30))
    own_outer = np.min(np.abs(np.c_[fv_own, fv_own - [60, 40, 20]]), 1) < 0.6
    own_outer &= ~((fv_own[:, 0] > 18) & (fv_own[:, 0] < 42) & (fv_own[:, 1] > 10) & (fv_own[:, 1] < 30))
    assert np.sqrt(np.mean(sdf(fv_own[own_outer]) ** 2)) > 0.25
    assert np.sqrt(np.mean(sdf(fv[on_outer]) ** 2)) < 0.03
    assert mesh_measures(fv, ff)["watertight"]


def test_cleanup_snaps_again_after_the_re_extraction_and_stays_a_solid():
    """The noisy box with a hole (noise 0.3 of a 1-unit voxel) through clean_mesh with flattening and
    the solid re-extraction: the second snap (on the re-extracted surface, then re-extracted again)
    is kept, the result is a valid solid as a CAD program reads it, and it lies at RMS 0.029 from the
    true surface (bound 0.05; the first snap and its re-extraction alone: 0.103)."""
    from stages.mesh.config import MeshConfig, PlanesConfig
    from stages.mesh import clean_mesh
    from stages.mesh.export import solid_check

    v, f, sdf = box_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    noisy = v + np.asarray(m.vertex_normals) * np.random.default_rng(0).normal(0, 0.3, len(v))[:, None]
    cfg = MeshConfig(planes=PlanesConfig(flatten=True), max_faces=0)
    fv, ff, _, steps = clean_mesh(noisy, f, np.full_like(v, 0.5), cfg, voxel=1.0)
    second = steps["planes"]["second_pass"]
    assert second["kept"] and second["planes"] == 10, second
    assert solid_check(fv, ff)["valid_solid"]
    assert np.sqrt(np.mean(sdf(noisy) ** 2)) > 0.28
    assert np.sqrt(np.mean(sdf(fv) ** 2)) < 0.05


def test_a_level_region_at_the_ground_goes_back_onto_it_when_the_underside_was_closed_there():
    """The box with a hole standing on z = 0 with its underside lifted 0.3 tolerance (what the grid's
    floor did to the sample's underside on each re-extraction: 0.14 mm over three passes): with
    ``on_ground`` the region goes back to z = 0 and nothing lies under it; without, the refit keeps the
    lift."""
    from stages.mesh.planes.snap import flatten_mesh

    v, f, _ = box_with_hole()
    lifted = v.copy()
    lifted[v[:, 2] < 1e-6, 2] = 0.3
    area = mesh_measures(v, f)["area"]
    kw = dict(tol=1.0, max_angle_deg=30.0, min_area=0.01 * area, square_deg=1.0)
    fv, _, _, info = flatten_mesh(lifted, f, np.full_like(v, 0.5), **kw, on_ground=True)
    ground = [p for p in info["planes"] if p["on_ground"]]
    assert len(ground) == 1 and ground[0]["offset"] == 0.0
    # to the solve's pull towards where a vertex was (stiffness 1e6: 3e-7)
    assert fv[:, 2].min() >= 0.0 and np.abs(fv[fv[:, 2] < 0.5, 2]).max() < 1e-5
    fv0, _, _, info0 = flatten_mesh(lifted, f, np.full_like(v, 0.5), **kw)
    assert not any(p["on_ground"] for p in info0["planes"])
    assert fv0[:, 2].min() == pytest.approx(0.3, abs=1e-5)
