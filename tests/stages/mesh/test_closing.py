"""Closing: Poisson (trimmed, repeatable), fan fill, and the underside closed onto the ground."""
from __future__ import annotations


import numpy as np
import pytest

from pipeline.evaluate import mesh_errors
from stages.mesh import clean_mesh
from stages.mesh.export import mesh_measures
from stages.mesh.ground import close_to_ground, join_pinched
from stages.mesh.topology import boundary_loops
from tests.stages.mesh.meshes import cleanup_cfg, frame_seen_from_above, frame_truth, sphere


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

    from stages.mesh.closing import poisson_surface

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
    from stages.mesh.closing import fill_small_loops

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


def test_close_to_ground_keeps_a_through_hole_open_and_closes_the_underside():
    v, f, true_volume = frame_seen_from_above()
    loops = boundary_loops(len(v), f)
    assert len(loops) == 3  # the underside's rim, the hole's ragged rim, the hole in the wall

    def hole_rim(points):  # what the masks say on the sample: the ground shows through the hole
        return bool(np.all((np.abs(points[:, 0] - 0.015) < 0.026) & (np.abs(points[:, 1]) < 0.0185)))

    v2, f2, _, info = close_to_ground(v, f, np.full_like(v, 0.5), 0.005, 0.001, hole_rim)
    assert info == {"ground_loops": 1, "through_loops": 1, "faces_added": info["faces_added"]}, info
    left = boundary_loops(len(v2), f2)
    assert len(left) == 1 and np.all(v2[left[0], 2] < 0.005)  # only the wall's hole, for the hole closing
    v3, f3, _, _ = clean_mesh(v2, f2, np.full_like(v2, 0.5), cleanup_cfg())
    figures = mesh_measures(v3, f3)
    assert figures["watertight"] and figures["components"] == 1 and figures["genus"] == 1, figures
    # the hole stays a through-hole: the volume is the frame's (measured: 0.014 % off; the outline's
    # corners are rounded by about a voxel)
    assert abs(figures["volume"] - true_volume) < 0.001 * true_volume, (figures["volume"], true_volume)
    truth_v, truth_f = frame_truth()
    e = mesh_errors(v3, f3, truth_v, truth_f, samples=100_000, threshold=0.0015)
    assert e["fscore"] > 0.999 and e["chamfer"] < 2e-5, e  # measured: 1.0 and 1.3 um

    # capping each loop on its own, as before: a lid in the hole, a floor under it (measured: volume
    # +6.4 %, F 0.943)
    v4, f4, _, _ = clean_mesh(v, f, np.full_like(v, 0.5), cleanup_cfg())
    capped = mesh_measures(v4, f4)
    assert capped["volume"] > true_volume + 0.25 * 0.05 * 0.035 * 0.045, capped  # a quarter of the hole filled
    assert mesh_errors(v4, f4, truth_v, truth_f, samples=100_000, threshold=0.0015)["fscore"] < 0.97


def test_close_to_ground_leaves_an_object_without_a_rim_on_the_ground_alone():
    v, f = sphere(0.02, 40, (0, 0, 0.05))
    f = f[v[f].mean(1)[:, 2] > 0.035]  # open at the bottom, but 15 mm above the ground
    _, f2, _, info = close_to_ground(v, f, np.full_like(v, 0.5), 0.005, 0.001)
    assert "skipped" in info and len(f2) == len(f)


def test_rims_that_touch_at_a_vertex_are_one_footprint():
    assert join_pinched([[1, 2, 3, 4], [9, 8], [4, 5, 6]]) == [[4, 1, 2, 3, 4, 5, 6], [9, 8]]
