"""Mesh cleanup, export, metric scale and the geometry error measures, on meshes with known answers."""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from pipeline.evaluate import mesh_errors, sample_surface, visible_from_cameras
from vision.geometry import fit_plane, frame_from_axes, look_at, apply_transform, triangulate, umeyama_sim3
from stages.mesh import step as step_export
from stages.mesh.cleanup import clean_mesh
from stages.mesh.export import export_mesh, mesh_measures
from stages.mesh.ground import close_to_ground, join_pinched
from stages.mesh.markers import marker_scale, triangulate_markers
from stages.mesh.topology import boundary_loops


def sphere(radius=1.0, resolution=30, centre=(0, 0, 0)):
    m = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    return np.asarray(m.vertices) + centre, np.asarray(m.triangles)


def plane(size=10.0, n=40, z=0.0):
    m = o3d.geometry.TriangleMesh.create_box(size, size, 1e-9)
    xs = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    del m
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


# -------------------------------------------------------------------- error measures, known answers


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


def test_sim3_alignment_of_poses_recovers_a_random_similarity():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, R, t = umeyama_sim3(pts, 2.5 * pts @ q.T + [1e5, 3, -2])
    assert abs(s - 2.5) < 1e-9 and np.allclose(R, q) and np.allclose(t, [1e5, 3, -2])


# -------------------------------------------------------------------- triangulation and levelling


def test_triangulation_is_exact_far_from_the_origin():
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    X = np.array([1e5 + 0.3, -2e5 + 0.1, 50.2])
    c2ws = [look_at(X + [3 * np.cos(a), 3 * np.sin(a), 1.0], X) for a in (0.0, 0.7, 1.9)]
    uv = []
    for c in c2ws:
        pc = (X - c[:3, 3]) @ c[:3, :3]
        uv.append(K[:2, :2] @ (pc[:2] / pc[2]) + K[:2, 2])
    np.testing.assert_allclose(triangulate(np.array(uv), np.stack([K] * 3), np.stack(c2ws)), X, atol=1e-6)


def test_levelling_frame_puts_the_plane_at_z_zero():
    rng = np.random.default_rng(1)
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    pts = 5 + rng.normal(size=(50, 1)) * u + rng.normal(size=(50, 1)) * w
    c, normal, rms = fit_plane(pts)
    T = frame_from_axes(c, normal, u)
    assert rms < 1e-9 and np.abs(apply_transform(T, pts)[:, 2]).max() < 1e-9
    assert np.allclose(np.linalg.det(T[:3, :3]), 1.0)


# -------------------------------------------------------------------- cleanup and export


def test_cleanup_removes_junk_and_closes_small_holes():
    v, f = sphere(1.0, 30)
    hole = np.nonzero((f == np.argmax(v[:, 2])).any(1))[0]  # the fan around the north pole
    f_holed = np.delete(f, hole, 0)
    speck_v, speck_f = sphere(0.01, 4, (3, 0, 0))  # a floater
    verts = np.concatenate([v, speck_v])
    faces = np.concatenate([f_holed, f_holed[:10], speck_f + len(v)])  # with duplicate faces
    assert not mesh_measures(verts, faces)["watertight"]

    from dataclasses import replace

    from pipeline.config import MeshConfig

    Cfg = MeshConfig(min_component_fraction=0.02, max_hole_edges=100, smooth_steps=0, max_faces=0)

    cv, cf, cc, steps = clean_mesh(verts, faces, np.full_like(verts, 0.5), Cfg)
    m = mesh_measures(cv, cf)
    assert m["watertight"] and m["components"] == 1 and m["edge_manifold"], m
    assert steps["faces_added_closing_holes"] > 0
    assert m["volume"] == pytest.approx(4 / 3 * np.pi, rel=0.03)

    Small = replace(Cfg, max_faces=500)
    dv, df, _, steps = clean_mesh(verts, faces, np.full_like(verts, 0.5), Small)
    assert len(df) <= 500 and mesh_measures(dv, df)["watertight"]  # decimation ran after hole closing


def test_poisson_trim_caps_what_no_fused_surface_supports_instead_of_a_dome():
    """A sphere (r 0.5) with everything above z = 0.2 unseen: Poisson bulges a dome up to z ~ 0.4; with
    mesh.poisson_trim_voxels = 3 the faces more than 3 voxels from the seen surface go and the hole is
    capped just above the cut. Both come out closed."""
    from pipeline.config import MeshConfig

    v, f = sphere(0.5, 60)
    f = f[np.all(v[f][..., 2] < 0.2, axis=1)]
    voxel, top = 0.02, {}
    for trim in (0.0, 3.0):
        cfg = MeshConfig(poisson_trim_voxels=trim, max_faces=0)
        cv, cf, _, steps = clean_mesh(v, f, np.full_like(v, 0.5), cfg, poisson_voxel=voxel, voxel=voxel)
        assert mesh_measures(cv, cf)["watertight"], trim
        top[trim] = float(cv[:, 2].max())
    assert steps["poisson"]["faces_trimmed"] > 0
    assert top[0.0] > 0.35 and top[3.0] < 0.2 + 4.5 * voxel, top


def test_poisson_closing_gives_the_same_surface_every_run():
    """The same fused surface through the Poisson closing three times: the same vertices in the same
    order (with pymeshlab's default 16 threads the order changed from run to run, and with it the
    planes found and the CAD mesh of a robovision capture)."""
    import pymeshlab as ml

    from stages.mesh.cleanup import poisson_surface

    v, f = sphere(0.5, 80)
    v = v + np.random.default_rng(0).normal(0, 0.004, v.shape)
    out = []
    for _ in range(3):
        ms = ml.MeshSet()
        ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32),
                            v_color_matrix=np.full((len(v), 4), 0.5)))
        poisson_surface(ms, 7)
        out.append((ms.current_mesh().vertex_matrix().copy(), ms.current_mesh().face_matrix().copy()))
    assert len(out[0][1]) > 1000
    for vv, ff in out[1:]:
        assert np.array_equal(vv, out[0][0]) and np.array_equal(ff, out[0][1])


def test_fan_fill_closes_two_holes_that_touch_at_a_vertex():
    """Two holes sharing one rim vertex (two border edges leave it: the rim pymeshlab refuses): each is
    closed by its own fan, so no edge stays open and the volume is the sphere's."""
    from stages.mesh import fill_small_loops

    v, f = sphere(1.0, 30)
    pinch = int(np.argmax(v[:, 0]))
    around = np.nonzero((f == pinch).any(1))[0]
    # two faces at the pinch vertex that share no edge: two triangular holes touching at one vertex
    a = around[0]
    b = next(k for k in around[1:] if len(set(f[a]) & set(f[k])) == 1)
    holed = np.delete(f, [a, b], 0)
    m = mesh_measures(v, holed)
    assert m["boundary_edges"] == 6 and not m["watertight"]
    fv, ff, _, added = fill_small_loops(v, holed, np.full_like(v, 0.5), 100)
    m = mesh_measures(fv, ff)
    assert added == 6 and m["watertight"] and m["boundary_edges"] == 0, m
    assert m["volume"] == pytest.approx(mesh_measures(v, f)["volume"], rel=1e-3)


def _frame_seen_from_above():
    """The sample's frame with a through-hole (metres) as a TSDF gives it: no underside, and the
    inside of the hole only down to 15-25 mm, with a ragged rim; plus a small hole in an outer wall
    near the ground."""
    from scenes.synth import frame_with_hole

    v, f = frame_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m = m.subdivide_midpoint(6).remove_duplicated_vertices()
    v, f = np.asarray(m.vertices), np.asarray(m.triangles)
    c = v[f].mean(1)
    in_hole = (np.abs(c[:, 0] - 0.015) < 0.0251) & (np.abs(c[:, 1]) < 0.0176)
    ragged = 0.02 + 0.005 * np.sin(c[:, 0] * 400 + c[:, 1] * 300)
    wall_hole = (np.abs(c[:, 1] + 0.045) < 1e-6) & (np.abs(c[:, 0]) < 0.003) & (c[:, 2] > 0.0015) & (c[:, 2] < 0.004)
    keep = (c[:, 2] > 1e-6) & ~(in_hole & (c[:, 2] < ragged)) & ~wall_hole
    return v, f[keep], 0.12 * 0.09 * 0.045 - 0.05 * 0.035 * 0.045


def test_close_to_ground_keeps_a_through_hole_open_and_closes_the_underside():
    v, f, true_volume = _frame_seen_from_above()
    loops = boundary_loops(len(v), f)
    assert len(loops) == 3  # the underside's rim, the hole's ragged rim, the hole in the wall

    def hole_rim(points):  # what the masks say on the sample: the ground shows through the hole
        return bool(np.all((np.abs(points[:, 0] - 0.015) < 0.026) & (np.abs(points[:, 1]) < 0.0185)))

    v2, f2, _, info = close_to_ground(v, f, np.full_like(v, 0.5), 0.005, 0.001, hole_rim)
    assert info == {"ground_loops": 1, "through_loops": 1, "faces_added": info["faces_added"]}, info
    left = boundary_loops(len(v2), f2)
    assert len(left) == 1 and np.all(v2[left[0], 2] < 0.005)  # only the wall's hole, for the hole closing
    v3, f3, _, _ = clean_mesh(v2, f2, np.full_like(v2, 0.5), _cleanup_cfg())
    figures = mesh_measures(v3, f3)
    assert figures["watertight"] and figures["components"] == 1 and figures["genus"] == 1, figures
    # the hole stays a through-hole: the volume is the frame's (measured: 0.014 % off; the outline's
    # corners are rounded by about a voxel)
    assert abs(figures["volume"] - true_volume) < 0.001 * true_volume, (figures["volume"], true_volume)
    truth_v, truth_f = _frame_truth()
    e = mesh_errors(v3, f3, truth_v, truth_f, samples=100_000, threshold=0.0015)
    assert e["fscore"] > 0.999 and e["chamfer"] < 2e-5, e  # measured: 1.0 and 1.3 um

    # capping each loop on its own, as before: a lid in the hole, a floor under it (measured: volume
    # +6.4 %, F 0.943)
    v4, f4, _, _ = clean_mesh(v, f, np.full_like(v, 0.5), _cleanup_cfg())
    capped = mesh_measures(v4, f4)
    assert capped["volume"] > true_volume + 0.25 * 0.05 * 0.035 * 0.045, capped  # a quarter of the hole filled
    assert mesh_errors(v4, f4, truth_v, truth_f, samples=100_000, threshold=0.0015)["fscore"] < 0.97


def test_close_to_ground_leaves_an_object_without_a_rim_on_the_ground_alone():
    v, f = sphere(0.02, 40, (0, 0, 0.05))
    f = f[v[f].mean(1)[:, 2] > 0.035]  # open at the bottom, but 15 mm above the ground
    _, f2, _, info = close_to_ground(v, f, np.full_like(v, 0.5), 0.005, 0.001)
    assert "skipped" in info and len(f2) == len(f)


def test_the_marker_plane_is_refined_by_the_points_on_the_ground():
    """A rough ground (0.8 units low and 1 deg off, as a few marker corners give it) refined by noisy
    points on the true ground, beside an object's walls and top and stray points: the plane comes back
    to a tenth of the points' noise; with too few points, or none near the rough plane, it is refused."""
    from scipy.spatial.transform import Rotation

    from stages.mesh import refine_ground_plane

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

    from stages.mesh import rim_plane

    v, f, _ = _frame_seen_from_above()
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


def test_rims_that_touch_at_a_vertex_are_one_footprint():
    assert join_pinched([[1, 2, 3, 4], [9, 8], [4, 5, 6]]) == [[4, 1, 2, 3, 4, 5, 6], [9, 8]]


def _frame_truth():
    from scenes.synth import frame_with_hole

    return frame_with_hole()


def _cleanup_cfg():
    from pipeline.config import MeshConfig

    return MeshConfig(max_faces=0)


def test_export_round_trip_keeps_counts_and_states_units(tmp_path):
    import pymeshlab as ml

    v, f = sphere(20.0, 20)
    col = (v - v.min(0)) / np.ptp(v, 0)
    files = export_mesh(tmp_path, v, f, col, "mm")
    assert files == {"ply": "mesh.ply", "obj": "mesh.obj", "stl": "mesh.stl", "glb": "mesh.glb", "3mf": "mesh.3mf"}
    for name in ("mesh.ply", "mesh.obj", "mesh.stl"):
        path = tmp_path / name
        m = o3d.io.read_triangle_mesh(str(path))
        ms = ml.MeshSet()
        ms.load_new_mesh(str(path))
        assert len(m.triangles) == len(f) == ms.current_mesh().face_number(), name
        if name != "mesh.stl":  # STL stores each triangle's corners: the readers merge or keep them
            assert len(m.vertices) == len(v) == ms.current_mesh().vertex_number(), name
    assert b"comment units: mm" in (tmp_path / "mesh.ply").read_bytes()[:400]
    assert (tmp_path / "mesh.obj").read_text().startswith("# units: mm")
    head = (tmp_path / "mesh.stl").read_bytes()[:80]
    assert b"units: mm" in head and not head.startswith(b"solid")
    ply = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(ply.vertex_colors), col, atol=1 / 255)


def test_decimation_for_cad_keeps_the_shape_and_says_how_far_it_moved():
    """A fine sphere decimated tenfold: closed and manifold still, about the asked face count, and the
    reported deviation bounds the true one (the decimated vertices' distance from the sphere, and the
    sphere's chordal error at the new edge length) without being far above it."""
    from stages.mesh import decimate

    v, f = sphere(20.0, 60)
    col = np.full_like(v, 0.5)
    vd, fd, _, info = decimate(v, f, col, len(f) // 10)
    assert abs(len(fd) - len(f) // 10) <= 0.02 * len(f) // 10 and info["faces_full"] == len(f)
    figures = mesh_measures(vd, fd)
    assert figures["watertight"] and figures["edge_manifold"] and figures["components"] == 1
    radial = np.abs(np.linalg.norm(vd, axis=1) - 20.0)
    assert radial.max() <= info["deviation_max"] + 1e-3
    assert 0 < info["deviation_mean"] < info["deviation_max"] < 0.01 * 40.0  # under 1 % of the size
    diag = np.linalg.norm(np.ptp(v, axis=0))
    assert info["deviation_max_rel_diagonal"] == pytest.approx(info["deviation_max"] / diag)
    # a flat face stays flat: a finely split box collapses to its planes with no deviation
    box = o3d.geometry.TriangleMesh.create_box(30, 20, 10).subdivide_midpoint(4)
    vb, fb = np.asarray(box.vertices), np.asarray(box.triangles)
    vd, fd, _, info = decimate(vb, fb, np.full_like(vb, 0.5), 200)
    assert len(fd) <= 200 and info["deviation_max"] < 1e-5 * 30 and mesh_measures(vd, fd)["watertight"]  # float32



def _box_with_hole(cell=1.0):
    """A 60 x 40 x 20 box with a 20 x 16 through-hole, as marching cubes gives it from the exact signed
    distance (its faces exactly planar, its edges bevelled within a cell), and that distance."""
    from skimage.measure import marching_cubes

    def box(p, lo, hi):
        q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)

    def sdf(p):
        return np.maximum(box(p, np.array([0.0, 0, 0]), np.array([60.0, 40, 20])),
                          -box(p, np.array([20.0, 12, -10]), np.array([40.0, 28, 30])))

    axes = [np.arange(-5, n, cell) for n in (66, 46, 26)]
    v, f, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(cell,) * 3)
    return v - 5.0, f.astype(np.int64), sdf


def test_planes_of_a_noisy_box_with_a_hole_come_back_and_flattening_puts_it_on_them():
    """Ten planes (six outer faces, four hole walls) under 0.15 of noise: all found, each offset to
    0.1 (measured: 0.08 at most, a hole wall), and the flattened vertices' distance from the true surface
    0.15 -> 0.010 RMS (bound 0.02; edge and corner vertices go onto the planes' intersections: max 0.06)."""
    from stages.mesh.planes import flatten_mesh

    v, f, sdf = _box_with_hole()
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
    from stages.mesh.planes import flatten_mesh

    v, f, sdf = _box_with_hole()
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

    from stages.mesh.planes import flatten_mesh

    v0, f0, sdf = _box_with_hole()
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
    import dataclasses

    from pipeline.config import MeshConfig
    from stages.mesh import clean_mesh
    from stages.mesh.export import solid_check

    v, f, sdf = _box_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    noisy = v + np.asarray(m.vertex_normals) * np.random.default_rng(0).normal(0, 0.3, len(v))[:, None]
    cfg = dataclasses.replace(MeshConfig(), flatten_planes=True, max_faces=0)
    fv, ff, _, steps = clean_mesh(noisy, f, np.full_like(v, 0.5), cfg, voxel=1.0)
    second = steps["planes"]["second_pass"]
    assert second["kept"] and second["planes"] == 10, second
    assert solid_check(fv, ff)["valid_solid"]
    assert np.sqrt(np.mean(sdf(noisy) ** 2)) > 0.28
    assert np.sqrt(np.mean(sdf(fv) ** 2)) < 0.05


def test_decimating_a_box_with_a_hole_keeps_it_closed_and_on_its_planes():
    """Twentyfold fewer faces: still closed with its hole (genus 1), every face within half a cell of the
    true surface (measured 0.4998: the bevels) and every full vertex on the decimated surface (1e-5).
    The input repeats vertices where marching cubes met exact grid zeros; unwelded, the collapse cut
    the edges by 1.6 cells and one sample a face did not see it."""
    from stages.mesh import decimate

    v, f, sdf = _box_with_hole()
    assert len(np.unique(v, axis=0)) < len(v)  # the repeated vertices this test is about
    vd, fd, _, info = decimate(v, f, np.full_like(v, 0.5), len(f) // 20)
    m = mesh_measures(vd, fd)
    assert m["watertight"] and m["genus"] == 1, m
    w = np.random.default_rng(1).dirichlet([1, 1, 1], size=(20, len(fd)))
    on_faces = np.abs(sdf((vd[fd][None] * w[..., None]).sum(2)))
    assert on_faces.max() < 0.5 + 1e-3
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vd.astype(np.float32)), o3d.core.Tensor(fd.astype(np.uint32)))
    full_to_decimated = scene.compute_distance(o3d.core.Tensor(v.astype(np.float32))).numpy()
    assert full_to_decimated.max() < 1e-3 and full_to_decimated.max() <= info["deviation_max"] + 1e-4

def test_a_needle_tip_and_a_pit_are_moved_back_and_nothing_else_moves():
    """Robovision 12_12_50's CAD max deviation was one needle tip (0.22 mm on 0.24 mm edges, its angles
    summing to 124 deg). On the box with a hole, one vertex pulled out and one pushed in two cells:
    both back on the face to 0.05 cell, every other vertex bit-identical (the bevelled edges and
    corners too, and the vertices marching cubes repeats there). A sharp box's corners (270 deg) and an open sheet's rim (90-180 deg) are left alone."""
    from stages.mesh.cleanup import despike, vertex_angle_sums

    v, f, sdf = _box_with_hole()
    top = np.nonzero((np.abs(v[:, 2] - 20) < 1e-6) & (np.abs(v[:, 0] - 8) < 0.6) & (np.abs(v[:, 1] - 6) < 0.6))[0][0]
    side = np.nonzero((np.abs(v[:, 1]) < 1e-6) & (np.abs(v[:, 0] - 50) < 0.6) & (np.abs(v[:, 2] - 10) < 0.6))[0][0]
    spiky = v.copy()
    spiky[top, 2] += 2.0
    spiky[side, 1] += 2.0  # into the box: a pit
    angles = vertex_angle_sums(spiky, f)
    assert angles[top] < 180 and angles[side] < 180 and np.sort(angles)[2] > 180
    out, info = despike(spiky, f, 180.0)
    assert info["vertices_moved"] == 2 and info["rounds"] == 1 and info["max_move"] == pytest.approx(2.0, abs=0.3)
    assert abs(sdf(out[[top, side]])).max() < 0.05
    others = np.setdiff1d(np.arange(len(v)), [top, side])
    assert np.array_equal(out[others], v[others])

    box = o3d.geometry.TriangleMesh.create_box(30, 20, 10).subdivide_midpoint(3)
    vb, fb = np.asarray(box.vertices), np.asarray(box.triangles)
    assert vertex_angle_sums(vb, fb).min() == pytest.approx(270.0)
    assert despike(vb, fb, 180.0)[1]["vertices_moved"] == 0
    vp, fp = plane()
    assert vertex_angle_sums(vp, fp).min() == pytest.approx(90.0)
    assert despike(vp, fp, 180.0)[1]["vertices_moved"] == 0


def test_a_crossing_repair_that_ruins_the_decimated_mesh_is_rejected_and_the_deviation_says_so():
    """Unwelded (weld=False), the box with a hole and a one-cell tip decimates with crossing faces both
    ways, and cutting them out left 1 face of the 1 014 asked. That repair is refused: the collapse with
    the fewest crossings is kept, and its reported max deviation covers how far its faces really are
    from the full mesh (7.3, sampled; pymeshlab's default maxdist had dropped such samples)."""
    from stages.mesh import decimate

    v, f, _ = _box_with_hole()
    top = np.nonzero((np.abs(v[:, 2] - 20) < 1e-6) & (np.abs(v[:, 0] - 8) < 0.6) & (np.abs(v[:, 1] - 6) < 0.6))[0][0]
    v = v.copy()
    v[top, 2] += 1.0
    vd, fd, _, info = decimate(v, f, np.full_like(v, 0.5), len(f) // 20, weld=False)
    assert "rejected" in info["crossing_faces_repaired"] and len(fd) > 0.5 * (len(f) // 20)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    w = np.random.default_rng(0).dirichlet([1, 1, 1], size=(20, len(fd)))
    off = scene.compute_distance(o3d.core.Tensor((vd[fd][None] * w[..., None]).sum(2).reshape(-1, 3).astype(np.float32))).numpy()
    assert off.max() > 3.0 and info["deviation_max"] >= off.max() - 0.05
    _, fw, _, welded = decimate(v, f, np.full_like(v, 0.5), len(f) // 20)
    assert welded["crossing_faces_repaired"] is None and welded["deviation_max"] < 0.05


def test_the_stl_check_reads_the_file_as_a_cad_program_does(tmp_path):
    """Closed and clean: a valid solid. Two spheres that overlap: each closed, but the file's faces cross,
    which the in-memory measures do not see."""
    from stages.mesh import stl_check

    v, f = sphere(20.0, 20)
    export_mesh(tmp_path, v, f, np.full_like(v, 0.5), "mm")
    ok = stl_check(tmp_path / "mesh.stl")
    assert ok["valid_solid"] and ok["self_intersecting_faces"] == 0
    v2, f2 = sphere(20.0, 20, (15.0, 0, 0))
    vv, ff = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    assert mesh_measures(vv, ff)["watertight"]
    export_mesh(tmp_path, vv, ff, np.full_like(vv, 0.5), "mm")
    bad = stl_check(tmp_path / "mesh.stl")
    assert bad["closed"] and bad["edge_manifold"] and bad["self_intersecting_faces"] > 0 and not bad["valid_solid"]



def test_crossing_faces_are_told_from_coplanar_neighbours():
    """Two coplanar triangles 0.2 apart (marching cubes makes many) do not cross; two that pierce each
    other do, and so does a coplanar pair that overlaps; pairs sharing a vertex are not tested."""
    from stages.mesh.export import true_crossings

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],            # 0: in z = 0
                  [1.2, 0, 0], [2.2, 0, 0], [1.2, 1, 0],      # 1: beside it, coplanar, disjoint
                  [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5],  # 2: through face 0
                  [0.1, 0.1, 0], [0.6, 0.1, 0], [0.1, 0.6, 0]],  # 3: coplanar with 0, overlapping it
                 float)
    f = np.arange(12).reshape(4, 3)
    hit = set(true_crossings(v, f, [0, 1, 2, 3]).tolist())
    assert hit == {0, 2, 3}, hit
    assert set(true_crossings(v, f[:2], [0, 1]).tolist()) == set()


def test_two_sheets_pinched_at_one_position_are_cut_apart_and_closed():
    """Two closed boxes touching at a corner, the corner a vertex of each: manifold in memory, but an STL
    reader merges the two corners into one non-manifold vertex (what pymeshlab's own repair of a
    non-manifold vertex leaves too). The check on arrays sees it as the STL check does; the repair cuts
    the faces around it and closes both boxes again: two valid pieces."""
    import pymeshlab as ml

    from stages.mesh.export import solid_check
    from stages.mesh.solid import pinched_face_ids, remove_crossing_faces

    box = o3d.geometry.TriangleMesh.create_box(1, 1, 1).subdivide_midpoint(3)
    v1, f1 = np.asarray(box.vertices), np.asarray(box.triangles)
    v, f = np.concatenate([v1, v1 + 1.0]), np.concatenate([f1, f1 + len(v1)])
    assert mesh_measures(v, f)["vertex_manifold"]
    assert not solid_check(v, f)["vertex_manifold"] and not solid_check(v, f)["valid_solid"]
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    assert len(pinched_face_ids(ms)) == 9  # the faces around that corner: 6 in one box, 3 in the other
    out = remove_crossing_faces(ms)
    m = ms.current_mesh()
    assert out["pinched_left"] == 0 and solid_check(m.vertex_matrix(), m.face_matrix())["valid_solid"]
    assert mesh_measures(m.vertex_matrix(), m.face_matrix())["components"] == 2


def test_cutting_out_crossing_faces_leaves_the_other_meshes_of_the_set():
    """Two spheres through each other: their crossing band is cut out (fewer crossing faces after), and
    the mesh set still holds the mesh decimate measures its deviation against (this once cleared it)."""
    import pymeshlab as ml

    from stages.mesh.solid import crossing_faces, remove_crossing_faces

    v1, f1 = sphere(20.0, 20)
    v2, f2 = sphere(20.0, 20, (15.0, 0, 0))
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v1, face_matrix=f1.astype(np.int32)))
    ms.add_mesh(ml.Mesh(vertex_matrix=np.vstack([v1, v2]), face_matrix=np.vstack([f1, f2 + len(v1)]).astype(np.int32)))
    before = crossing_faces(ms)
    out = remove_crossing_faces(ms)
    assert before > 0 and out["faces_removed"] >= before and out["left"] < before
    assert ms.mesh_number() >= 2 and ms.mesh(0).face_number() == len(f1)

def test_solid_remesh_keeps_a_clean_surface_and_makes_crossing_faces_a_valid_solid(tmp_path):
    """A clean sphere comes back on its surface (radial error a small fraction of the cell, volume to
    0.5 %). Two overlapping spheres in one mesh (closed, but their faces cross): the result is the
    boundary of what ray parity calls inside, the two spheres less their lens (2 V - 2 V_lens, the lens
    counted twice), and the STL as a CAD program reads it is a valid solid."""
    from stages.mesh import stl_check
    from stages.mesh.solid import remesh_solid

    r, cell = 20.0, 0.5
    v, f = sphere(r, 80)
    vs, fs, cs, info = remesh_solid(v, f, np.full_like(v, 0.5), cell)
    radial = np.abs(np.linalg.norm(vs, axis=1) - r)
    chord = r * (1 - np.cos(np.pi / 80))  # how far the input's faces are inside the true sphere
    assert radial.max() < chord + 0.1 * cell, (radial.max(), chord)
    m = mesh_measures(vs, fs)
    assert m["watertight"] and m["edge_manifold"] and m["components"] == 1
    assert m["volume"] == pytest.approx(mesh_measures(v, f)["volume"], rel=0.005)
    assert info["distance_queries"] < 0.2 * np.prod(info["grid"])  # distances only in the shell
    d = 15.0
    v2, f2 = sphere(r, 80, (d, 0, 0))
    vv, ff = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    vs, fs, _, info = remesh_solid(vv, ff, np.full_like(vv, 0.5), cell)
    export_mesh(tmp_path, vs, fs, np.full_like(vs, 0.5), "mm")
    check = stl_check(tmp_path / "mesh.stl")
    assert check["valid_solid"] and check["self_intersecting_faces"] == 0, check
    ball, lens = 4 / 3 * np.pi * r ** 3, np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    assert mesh_measures(vs, fs)["volume"] == pytest.approx(2 * ball - 2 * lens, rel=0.02)


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_round_trip_through_opencascade_is_a_valid_closed_solid_of_the_same_volume(tmp_path):
    """The CAD mesh as STEP: OCP reads the file back as one valid solid, closed, in the stated units,
    with the mesh's volume (pymeshlab's) within 0.5 %."""
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer

    step = step_export
    v, f = sphere(20.0, 16)
    v = v + np.array([500.0, -300.0, 40.0])  # away from the origin, as a levelled part need not be
    info = step.write_step(tmp_path / "mesh.step", v, f, "mm")
    assert info["valid"] and info["file"] == "mesh.step" and info["faces"] == len(f)
    shape = step.read_step(tmp_path / "mesh.step")
    assert BRepCheck_Analyzer(shape).IsValid()
    shells, faces = TopExp_Explorer(shape, TopAbs_SHELL), TopExp_Explorer(shape, TopAbs_FACE)
    n_faces = 0
    while faces.More():
        n_faces += 1
        faces.Next()
    assert shells.More() and shells.Current().Closed() and n_faces == len(f)
    volume = mesh_measures(v, f)["volume"]
    assert step.solid_volume(shape) == pytest.approx(volume, rel=5e-3)
    assert b"MILLI" in (tmp_path / "mesh.step").read_bytes()  # the length unit is in the file



@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_writes_each_planar_region_as_one_face(tmp_path):
    """The box with a hole, decimated tenfold: the STEP file read back is one valid solid of the mesh's
    volume (0.5 %) in which the six outer faces and the four hole walls are one planar B-rep face each
    (the ten faces of over 100 square units, all planes), and it has far fewer faces than the mesh has
    triangles (measured: 87 of 1 920; the bevels along the edges are strips of small faces)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepGProp import BRepGProp
    from OCP.GeomAbs import GeomAbs_Plane
    from OCP.GProp import GProp_GProps
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from skimage.measure import marching_cubes

    from stages.mesh import decimate

    _, _, sdf = _box_with_hole()
    axes = [np.arange(-5.3, n, 1.0) for n in (66, 46, 26)]  # no grid node on the surface: no coincident vertices
    v, f, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(1.0,) * 3)
    v, f = v - 5.3, f.astype(np.int64)
    vd, fd, _, _ = decimate(v, f, np.full_like(v, 0.5), len(f) // 10)
    diag = float(np.linalg.norm(np.ptp(vd, axis=0)))
    info = step_export.write_step(tmp_path / "mesh.step", vd, fd, "mm", plane_tol=1e-4 * diag)
    assert info["valid"] and info["planar_faces"]["kept"], info
    shape = step_export.read_step(tmp_path / "mesh.step")
    big = []
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        face = TopoDS.Face(explorer.Current())
        props = GProp_GProps()
        BRepGProp.SurfaceProperties_s(face, props)
        if props.Mass() > 100:
            big.append((props.Mass(), BRepAdaptor_Surface(face).GetType() == GeomAbs_Plane))
        explorer.Next()
    assert len(big) == 10 and all(is_plane for _, is_plane in big), big
    assert info["faces"] == step_export.count_faces(shape) < 0.1 * len(fd)
    assert step_export.solid_volume(shape) == pytest.approx(mesh_measures(vd, fd)["volume"], rel=5e-3)


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_of_a_mesh_the_kernel_refuses_says_so_instead_of_failing_the_stage(tmp_path):
    """Marching cubes on a grid whose nodes lie on the box's faces gives coincident vertices, and
    OpenCASCADE refuses their zero-length edges: write_step reports it (not valid, the error) and
    writes no file, with and without the planar faces (the pipeline's decimation welds them first)."""
    v, f, _ = _box_with_hole(cell=5.0)
    assert len(np.unique(v, axis=0)) < len(v)
    for tol in (0.0, 0.01):
        info = step_export.write_step(tmp_path / "mesh.step", v, f, "mm", plane_tol=tol)
        assert info["valid"] is False and "error" in info and not (tmp_path / "mesh.step").exists(), info


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_freecad_makes_a_valid_solid_of_the_cad_stl_and_reads_the_step_file(tmp_path):
    """FreeCAD, as a CAD user would use it (bench/freecad_check.py under freecadcmd): the CAD STL through
    Part.makeShapeFromMesh to a valid solid, the STEP file (a box with a hole, its planar regions one
    face each) read back as one valid solid with those faces, each with the mesh's volume. Skips where
    Debian's freecad is not installed."""
    import os
    import shutil
    import subprocess

    from stages.mesh.export import export_cad_mesh

    exe = shutil.which("freecadcmd")
    if exe is None:
        pytest.skip("freecadcmd not installed (Debian package freecad-python3)")
    from skimage.measure import marching_cubes

    from stages.mesh import decimate

    v, f = sphere(20.0, 24)
    export_cad_mesh(tmp_path, v, f, np.full_like(v, 0.5), "mm")
    _, _, sdf = _box_with_hole()  # the STEP file: a box with a hole whose planar regions are one face each
    axes = [np.arange(-5.3, n, 1.0) for n in (66, 46, 26)]
    bv, bf, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(1.0,) * 3)
    bv, bf, _, _ = decimate(bv - 5.3, bf.astype(np.int64), np.full_like(bv, 0.5), len(bf) // 10)
    written = step_export.write_step(tmp_path / "mesh.step", bv, bf, "mm", plane_tol=1e-4 * np.linalg.norm(np.ptp(bv, 0)))
    assert written["planar_faces"]["kept"]
    out = tmp_path / "fc.json"
    env = dict(os.environ, FC_STL=str(tmp_path / "mesh_cad.stl"), FC_STEP=str(tmp_path / "mesh.step"), FC_OUT=str(out))
    subprocess.run([exe, str(Path(__file__).resolve().parents[1] / "bench" / "freecad_check.py")], env=env,
                   capture_output=True, timeout=300)
    r = json.loads(out.read_text())
    volume = mesh_measures(v, f)["volume"]
    assert r["stl"]["solid_valid"] and r["stl"]["solids"] == 1 and not r["stl"]["mesh_self_intersections"], r
    assert r["stl"]["volume"] == pytest.approx(volume, rel=1e-3)
    assert r["step"]["valid"] and r["step"]["solids"] == 1 and r["step"]["faces"] == written["faces"] < len(bf) / 10
    assert r["step"]["volume"] == pytest.approx(mesh_measures(bv, bf)["volume"], rel=1e-3)

@pytest.mark.parametrize("units", ["mm", "cm", "sfm"])
def test_glb_and_3mf_round_trip_in_their_own_units(tmp_path, units):
    """GLB is in metres (glTF's definition), 3MF says millimetres: each read back (trimesh for both, and
    open3d for the GLB, as a viewer would) holds the same triangles at the right size, GLB with colours."""
    import trimesh

    v, f = sphere(20.0, 20)  # a 40-unit sphere
    col = (v - v.min(0)) / np.ptp(v, 0)
    export_mesh(tmp_path, v, f, col, units)
    metres = {"mm": 1e-3, "cm": 1e-2, "sfm": 1.0}[units]
    glb = trimesh.load(tmp_path / "mesh.glb", force="mesh", process=False)
    three = trimesh.load(tmp_path / "mesh.3mf", force="mesh", process=False)
    for m, scale in ((glb, metres), (three, metres * 1000 if units != "sfm" else 1.0)):
        assert len(m.faces) == len(f) and len(m.vertices) == len(v)
        np.testing.assert_allclose(m.vertices, v * scale, rtol=1e-6, atol=1e-9)
        assert m.is_watertight
    np.testing.assert_allclose(glb.visual.vertex_colors[:, :3] / 255, col, atol=1 / 255)
    assert b'unit="millimeter"' in zipfile.ZipFile(tmp_path / "mesh.3mf").read("3D/3dmodel.model")
    viewer = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.glb"))
    assert len(viewer.triangles) == len(f)


# -------------------------------------------------------------------- ArUco scale on the synthetic sample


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
    from stages.mesh import known_distance_points_world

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


def test_flat_faces_on_a_plane_of_grid_points_come_back_in_place_from_the_solid_re_extraction():
    """The box with a hole re-extracted on a grid whose cell puts its underside on a plane of grid
    points (the grid starts at the lowest vertex) and its top 0.01 cell below one: the distance floor
    (0.05 cell) moves them 0.048 and 0.038 cell; with the grid's start moved (grid_phase) they come back
    to 1e-3 cell (measured: 1e-8). A sphere has no large flat face and keeps the grid where it was."""
    from stages.mesh.solid import grid_phase, remesh_solid

    v, f, _ = _box_with_hole()
    cell = 20.0 / 19.99
    vs, fs, _, info = remesh_solid(v, f, np.full_like(v, 0.5), cell, keep_square_faces=True)
    assert info["grid_phase"][2] > 0
    assert abs(vs[:, 2].min()) < 1e-3 * cell and abs(vs[:, 2].max() - 20.0) < 1e-3 * cell
    assert abs(vs[:, 0].min()) < 1e-3 * cell and abs(vs[:, 0].max() - 60.0) < 1e-3 * cell
    vs0, _, _, info0 = remesh_solid(v, f, np.full_like(v, 0.5), cell)  # the grid where it was
    # measured: the underside 0.048 cell up, the top 0.038 cell down
    assert info0["grid_phase"] == [0.0, 0.0, 0.0]
    assert vs0[:, 2].min() > 0.03 * cell and vs0[:, 2].max() < 20 - 0.03 * cell
    sv, sf = sphere(20.0, 80)
    assert grid_phase(sv, sf, 0.5).tolist() == [0.0, 0.0, 0.0]


def test_a_level_region_at_the_ground_goes_back_onto_it_when_the_underside_was_closed_there():
    """The box with a hole standing on z = 0 with its underside lifted 0.3 tolerance (what the grid's
    floor did to the sample's underside on each re-extraction: 0.14 mm over three passes): with
    ``on_ground`` the region goes back to z = 0 and nothing lies under it; without, the refit keeps the
    lift."""
    from stages.mesh.planes import flatten_mesh

    v, f, _ = _box_with_hole()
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


def test_the_solid_re_extraction_of_an_object_on_the_ground_leaves_nothing_under_it():
    """The box with a hole standing 0.3 (0.6 cell) through the ground: with ``on_ground`` the volume is
    cut at z = 0, its underside comes out on it (measured 2e-16) and its top where it was; without, the
    underside stays under the ground."""
    from stages.mesh.solid import remesh_solid

    v, f, _ = _box_with_hole()
    sunk = v - [0.0, 0.0, 0.3]
    vs, fs, _, _ = remesh_solid(sunk, f, np.full_like(v, 0.5), 0.5, keep_square_faces=True, on_ground=True)
    assert abs(vs[:, 2].min()) < 1e-3 and abs(vs[:, 2].max() - 19.7) < 1e-3
    assert mesh_measures(vs, fs)["watertight"]
    vs0, _, _, _ = remesh_solid(sunk, f, np.full_like(v, 0.5), 0.5, keep_square_faces=True)
    assert vs0[:, 2].min() == pytest.approx(-0.3, abs=1e-3)
