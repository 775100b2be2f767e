"""Planes placed by the photos (stages/mesh/planes/photos.py), on images rendered here in closed form: a
textured plane seen by pinhole cameras, pixel centres at +0.5; and the snapping's reach (planes/find.py, planes/snap.py)."""
import numpy as np
import pytest

from stages.mesh.planes import photos as pp
from vision import photoconsistency
from stages.mesh.planes.find import find_planes, reach, regrow
from tests.vision.test_photoconsistency import look_at

W, H, F = 96, 72, 80.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
RNG = np.random.default_rng(5)
WAVES = [(RNG.uniform(0, 2 * np.pi), RNG.uniform(0.06, 0.14), RNG.uniform(0, 2 * np.pi)) for _ in range(6)]
NORMAL = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
OFFSET = 0.05
E1 = np.cross(NORMAL, [1.0, 0, 0])
E1 /= np.linalg.norm(E1)
E2 = np.cross(NORMAL, E1)


def texture(X, e1=E1, e2=E2):
    """A band-limited pattern in the plane's own coordinates, 5 to 12 pixels a period."""
    a, b = X @ e1, X @ e2
    out = np.full(a.shape, 0.5)
    for angle, wavelength, phase in WAVES:
        out += 0.07 * np.sin(2 * np.pi * (np.cos(angle) * a + np.sin(angle) * b) / wavelength + phase)
    return out


def render(c2w, textured=True, ss=4, normal=NORMAL, offset=OFFSET):
    """The plane normal . x = offset as a grey image (4x4 supersampled); the background (misses) is 0."""
    normal = np.asarray(normal, float)
    e1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    img = np.zeros((H, W))
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    for a in (np.arange(ss) + 0.5) / ss:
        for b in (np.arange(ss) + 0.5) / ss:
            d = np.stack([uu + a, vv + b, np.ones_like(uu, float)], -1) @ np.linalg.inv(K).T @ c2w[:3, :3].T
            t = (offset - normal @ c2w[:3, 3]) / (d @ normal)
            X = c2w[:3, 3] + t[..., None] * d
            img += np.where(t > 0, texture(X, e1, e2) if textured else 0.5, 0.0) / ss ** 2
    return img.astype(np.float32)


CENTRE = OFFSET * NORMAL
CAMERAS = [look_at(CENTRE + 1.0 * NORMAL + 0.35 * (np.cos(a) * E1 + np.sin(a) * E2), CENTRE)
           for a in np.radians([0, 60, 120, 180, 240, 300])]


def plane_mesh(normal, offset, half=0.4, n=24):
    """A grid of triangles on the plane n . x = offset about its point nearest CENTRE."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    origin = CENTRE - (normal @ CENTRE - offset) * normal
    s = np.linspace(-half, half, n + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    v = origin + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    q = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return v, f


def test_the_plane_homography_carries_pixels_as_the_ray_plane_intersection_does():
    rng = np.random.default_rng(0)
    ref, src = CAMERAS[0], CAMERAS[2]
    u, v = rng.uniform(0, W, 50), rng.uniform(0, H, 50)
    us, vs, ok = pp.plane_to_pixels(K, ref, K, src, NORMAL, OFFSET, u, v)
    Hm, a = photoconsistency.plane_homography(K, ref, K, src, NORMAL, OFFSET)
    p = np.stack([u, v, np.ones_like(u)], -1) @ Hm.T
    assert ok.all() and (np.sign(p[:, 2]) == np.sign(a)).all()
    np.testing.assert_allclose(p[:, 0] / p[:, 2], us, atol=1e-9)
    np.testing.assert_allclose(p[:, 1] / p[:, 2], vs, atol=1e-9)
    # and the point they both name is on the plane, where the source camera projects it
    X = ref[:3, 3] + ((OFFSET - NORMAL @ ref[:3, 3]) / (np.c_[u, v, np.ones(50)] @ np.linalg.inv(K).T @ ref[:3, :3].T @ NORMAL))[:, None] \
        * (np.c_[u, v, np.ones(50)] @ np.linalg.inv(K).T @ ref[:3, :3].T)
    xc = (X - src[:3, 3]) @ src[:3, :3]
    np.testing.assert_allclose(K[0, 0] * xc[:, 0] / xc[:, 2] + K[0, 2], us, atol=1e-9)


def test_windowed_ncc_is_one_for_an_affine_copy_minus_one_for_a_negative_and_zero_on_flat():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, (20, 30)).astype(np.float32)
    mask = np.ones(a.shape, bool)
    for b, want in ((2 * a + 0.3, 1.0), (1 - a, -1.0)):
        ncc, ok = photoconsistency.masked_window_ncc(a, b, mask, 5, 0.01)
        np.testing.assert_allclose(ncc[ok], want, atol=1e-4)
    ncc, ok = photoconsistency.masked_window_ncc(a, np.full_like(a, 0.4), mask, 5, 0.01)
    assert ok.sum() > 300 and np.abs(ncc[ok]).max() == 0.0
    # a window more than a third outside the mask is not judged
    mask[:, 15:] = False
    _, ok = photoconsistency.masked_window_ncc(a, a, mask, 5, 0.01)
    assert not ok[:, 15:].any() and ok[2:-2, 2:13].all() and not ok[:, 14].any()


def _views(textured=True):
    return [pp.View(K, c2w, render(c2w, textured)) for c2w in CAMERAS]


def test_a_plane_placed_off_and_turned_is_put_back_where_the_photos_agree():
    views = _views()
    # the fused face: 0.02 off (about a pixel footprint at this distance) and turned 2 deg
    turned = NORMAL * np.cos(np.radians(2)) + E1 * np.sin(np.radians(2))
    v, f = plane_mesh(turned, turned @ CENTRE + 0.02)
    planes = find_planes(v, f, 0.01, 15.0, 0.0)
    assert len(planes) == 1
    info = pp.refine_planes(planes, v, f, views, span=0.06, max_tilt_deg=5.0, levelled=False, tol=0.01)[0]
    assert pp.placed(info), info
    n = planes[0]["normal"] * np.sign(planes[0]["normal"] @ NORMAL)
    d = planes[0]["offset"] * np.sign(planes[0]["normal"] @ NORMAL)
    # measured: 0.035 deg and 6e-5 (a two-hundredth of the 0.0125 footprint); left where it was: 2 deg, 0.02 off
    assert np.degrees(np.arccos(min(1.0, n @ NORMAL))) < 0.2
    assert abs(n @ CENTRE - d) < 1e-3
    assert info["ncc_after"] > info["ncc_before"] and info["ncc_after"] > 0.95
    assert 1.5 < info["turned_deg"] < 2.5 and info["pairs"] >= 6


def test_an_upright_plane_only_turns_about_the_vertical():
    # in a levelled frame a plane squared upright (n_z = 0) stays so
    views = _views()
    n0 = np.array([1.0, 0.0, 0.0])
    v, f = plane_mesh(NORMAL, OFFSET)
    planes = [{"normal": n0, "offset": float(n0 @ CENTRE), "faces": np.arange(len(f)), "centre": CENTRE}]
    pp.refine_planes(planes, v, f, views, span=0.06, max_tilt_deg=5.0, levelled=True, tol=0.05)
    assert planes[0]["normal"][2] == 0.0


def test_a_plane_the_photos_cannot_judge_is_left_where_it_was():
    views = _views(textured=False)
    v, f = plane_mesh(NORMAL, OFFSET + 0.02)
    planes = find_planes(v, f, 0.01, 15.0, 0.0)
    before = (planes[0]["normal"].copy(), planes[0]["offset"])
    info = pp.refine_planes(planes, v, f, views, span=0.06, max_tilt_deg=5.0, levelled=False, tol=0.01)[0]
    assert not pp.placed(info) and "skipped" in info
    np.testing.assert_array_equal(planes[0]["normal"], before[0])
    assert planes[0]["offset"] == before[1]


@pytest.mark.parametrize("bump", [0.5, 3.0])
def test_the_snap_reaches_the_vertices_near_the_plane_joined_to_its_region_and_no_others(bump):
    v, f = plane_mesh([0, 0, 1.0], 0.0, half=1.0, n=20)
    v = v - CENTRE * [1, 1, 0]  # the grid about the origin, z = 0
    rng = np.random.default_rng(2)
    v[:, 2] += rng.uniform(-0.02, 0.02, len(v))
    lifted = np.linalg.norm(v[:, :2] - [0.5, 0.5], axis=1) < 0.15
    v[lifted, 2] += bump * 0.1
    # the region: the faces outside a band 0.2 < x < 0.7 (the rough part the plane finder missed), so
    # the region's box spans the grid
    cx = v[f][:, :, 0]
    region = np.nonzero((cx < 0.2).all(1) | (cx > 0.7).all(1))[0]
    # a coplanar patch inside the box, not joined to the grid
    pv, pf = plane_mesh([0, 0, 1.0], 0.0, half=0.05, n=2)
    pv = pv - CENTRE * [1, 1, 0] + [-0.5, 0.5, 0.0]
    v_all, f_all = np.concatenate([v, pv]), np.concatenate([f, pf + len(v)])
    plane = {"normal": np.array([0, 0, 1.0]), "offset": 0.0, "faces": region}
    got = reach(v_all, f_all, plane, tol=0.1)
    grid = np.zeros(len(v_all), bool)
    grid[:len(v)] = True
    assert not got[~grid].any()  # the separate patch
    if bump < 1:
        assert got[grid].all()
    else:  # the bump is 0.3 above the plane: outside tol, and the rest of the grid still reached around it
        assert not got[:len(v)][lifted].any() and got[:len(v)][~lifted].all()
    # regrow adds the connected faces that fit the plane as it is, and not the bump's
    planes = [dict(plane)]
    gained = regrow(v_all, f_all, planes, [True], tol=0.1, max_angle_deg=30.0)
    assert gained[0] > 0 and len(planes[0]["faces"]) > len(region)
    assert not np.isin(np.nonzero(np.isin(np.arange(len(f_all)), planes[0]["faces"]))[0], np.arange(len(f), len(f_all))).any()


def _box_planes(v, f, tol):
    from stages.mesh.planes.square import square_planes

    from stages.mesh.topology import surface_area

    planes = find_planes(v, f, tol, 30.0, 0.01 * surface_area(v, f))
    square_planes(planes, 1.0)
    return planes


def test_a_groove_along_the_foot_goes_onto_the_side_and_the_ground_when_both_are_known():
    """The fused surface's groove where a box side meets the ground (the sample's: 1-1.7 mm deep over
    its lowest 4 mm, past the snap's tolerance): with both planes trusted, the band along their edge
    goes onto the nearer of them, and the box comes back (its exact signed distance 0 there)."""
    from stages.mesh.planes.snap import edge_bands, flatten
    from tests.stages.mesh.meshes import box_with_hole

    v, f, sdf = box_with_hole()
    groove = (v[:, 1] < 0.5) & (v[:, 2] < 3.0) & (v[:, 2] > 0.5) & (v[:, 0] > 5) & (v[:, 0] < 55)
    v = v.copy()
    v[groove, 1] += 1.5  # 1.5 in from the side y = 0, over its lowest 3
    planes = _box_planes(v, f, 1.0)
    side = next(i for i, p in enumerate(planes) if abs(p["normal"][1]) > 0.99 and abs(p["offset"]) < 0.5)
    ground = next(i for i, p in enumerate(planes) if abs(p["normal"][2]) > 0.99 and abs(p["offset"]) < 0.5)
    only_side = edge_bands(v, f, planes, [i == side for i in range(len(planes))], 3.0)
    assert not only_side.any()  # one trusted plane has no edge
    bands = edge_bands(v, f, planes, [i in (side, ground) for i in range(len(planes))], 3.0)
    assert bands[groove].any(1).all() and set(np.nonzero(bands.any(0))[0]) == {side, ground}
    plain, _ = flatten(v, f, planes, 1.0)
    snapped, _ = flatten(v, f, planes, 1.0, extra=bands)
    # measured: the groove 1.5 from the box without the bands, 1.5e-6 with them
    assert np.abs(sdf(plain[groove])).max() > 1.0
    assert np.abs(sdf(snapped[groove])).max() < 1e-5  # the snap keeps a 1e-6 pull to where a vertex was


def test_a_fill_in_a_hole_corner_goes_onto_the_two_walls_and_a_face_elsewhere_is_not_a_fill():
    """A 45 deg strip across one of the hole's upright corners (what the fusion leaves there), which
    the photos would move in beyond their sweep: a fill between the two walls the photos placed, its
    vertices onto them. The ground, which no view sees, is in front of no two walls: not a fill."""
    from stages.mesh.planes.snap import corner_fills, flatten
    from tests.stages.mesh.meshes import box_with_hole

    v, f, sdf = box_with_hole()
    v = v.copy()
    # the hole is 20 < x < 40, 12 < y < 28: fill its corner at (20, 12) up to x + y = 38
    fill = (v[:, 0] - 20 + v[:, 1] - 12 < 6) & (v[:, 0] > 19.5) & (v[:, 1] > 11.5) & (v[:, 0] < 40) & (v[:, 1] < 28)
    t = 6 - (v[fill, 0] - 20 + v[fill, 1] - 12)
    v[fill, :2] += 0.5 * t[:, None]
    planes = _box_planes(v, f, 0.5)
    wall_x = next(i for i, p in enumerate(planes) if abs(p["normal"][0]) > 0.99 and abs(abs(p["offset"]) - 20) < 0.5)
    wall_y = next(i for i, p in enumerate(planes) if abs(p["normal"][1]) > 0.99 and abs(abs(p["offset"]) - 12) < 0.5)
    strip = next(i for i, p in enumerate(planes) if abs(abs(p["normal"][0]) - np.sqrt(0.5)) < 0.05)
    ground = next(i for i, p in enumerate(planes) if abs(p["normal"][2]) > 0.99 and abs(p["offset"]) < 0.5)
    info = [{"pairs": 9} if i in (wall_x, wall_y) else {"skipped": "-"} for i in range(len(planes))]
    # the photos would move the strip in towards the material, against its outward normal (the strip
    # faces the hole: +x, +y from the corner)
    outward_sign = float(np.sign(planes[strip]["normal"] @ [1.0, 1.0, 0.0]))
    info[strip] = {"skipped": "end", "best_shift_beyond": -outward_sign * 3.0}
    info[ground] = {"skipped": "no two views", "unseen": True}
    fills = corner_fills(v, f, planes, info, 1.0)  # the strip is 6 deep: within 10 tol
    assert fills == {strip: (min(wall_x, wall_y), max(wall_x, wall_y))}
    # moved the other way (out of the material) it is a face the photos put elsewhere: not a fill
    info[strip] = {"skipped": "end", "best_shift_beyond": outward_sign * 3.0}
    assert corner_fills(v, f, planes, info, 1.0) == {}
    # its vertices onto the walls: the box comes back there
    extra = np.zeros((len(v), len(planes)), bool)
    ids = np.unique(f[planes[strip]["faces"]])
    extra[ids, wall_x] = extra[ids, wall_y] = True
    keep = [i for i in range(len(planes)) if i != strip]
    snapped, _ = flatten(v, f, [planes[i] for i in keep], 0.5, extra=extra[:, keep])
    inside = fill & (v[:, 2] > 1) & (v[:, 2] < 19)
    assert np.abs(sdf(v[inside])).max() > 2.0 and np.abs(sdf(snapped[inside])).max() < 1e-6


def _wall(lean_deg):
    """An upright wall through CENTRE (normal x), turned ``lean_deg`` out of upright about y, seen by
    six cameras on its +x side; returns (views, normal)."""
    normal = np.array([np.cos(np.radians(lean_deg)), 0.0, np.sin(np.radians(lean_deg))])
    c2ws = [look_at(CENTRE + normal + 0.35 * np.array([0.0, np.cos(a), np.sin(a)]), CENTRE)
            for a in np.radians([0, 60, 120, 180, 240, 300])]
    return [pp.View(K, c2w, render(c2w, normal=normal, offset=float(normal @ CENTRE))) for c2w in c2ws], normal


@pytest.mark.parametrize("true_lean", [0.0, 1.5])
def test_a_plane_leaning_past_the_squaring_limit_is_squared_only_where_the_photos_agree(true_lean):
    """The fused wall leans 2 deg: past mesh.planes.square_deg, within mesh.planes.square_photo_deg.
    An upright wall: the photos place it within 0.01 deg of upright, the square plane scores the same
    (measured 1e-7 under), and it is squared exactly. A wall that truly leans 1.5 deg (a draft): the
    square plane scores 0.0097 under the placed one (1 deg: 0.0043, 2 deg: 0.017), ten times the NCC
    that squaring may lose, and it keeps its lean."""
    from stages.mesh.config import PlanesConfig

    drop = PlanesConfig().square_photo_ncc
    views, truth = _wall(true_lean)
    fused = np.array([np.cos(np.radians(2.0)), 0.0, np.sin(np.radians(2.0))])
    v, f = plane_mesh(fused, float(fused @ CENTRE) + 0.01)
    planes = find_planes(v, f, 0.01, 15.0, 0.0)
    info = pp.refine_planes(planes, v, f, views, span=0.06, max_tilt_deg=5.0, levelled=True, tol=0.01,
                            square_deg=PlanesConfig().square_photo_deg, square_ncc_drop=drop)[0]
    assert pp.placed(info), info
    test = info["square_by_photos"]
    n = planes[0]["normal"] * np.sign(planes[0]["normal"][0])
    if true_lean == 0.0:
        assert test["taken"] and n[2] == 0.0 and abs(test["ncc_placed"] - test["ncc_square"]) < 0.1 * drop
    else:
        assert not test["taken"] and test["ncc_placed"] - test["ncc_square"] > 5 * drop
        assert np.degrees(np.arccos(min(1.0, n @ truth))) < 0.1
    # squared or not, the plane passes where the wall is at its centre
    assert abs(n @ CENTRE - planes[0]["offset"] * np.sign(planes[0]["normal"][0])) < 1e-3


def test_squaring_a_plane_keeps_its_place_at_the_centre():
    from stages.mesh.planes.square import square_planes

    n = np.array([np.sin(np.radians(0.5)), 0.0, 0.0]) + np.array([0.0, 0.0, 1.0]) * np.cos(np.radians(0.5))
    c = np.array([3.0, -2.0, 7.0])
    p = {"normal": n, "offset": float(n @ c) + 0.3, "centre": c}  # placed 0.3 off its faces' centre
    square_planes([p], 1.0)
    assert np.allclose(p["normal"], [0, 0, 1.0]) and abs((p["offset"] - p["normal"] @ c) - 0.3) < 1e-12


def test_a_strip_across_a_corner_of_two_known_walls_comes_out_of_the_re_extraction_as_the_corner():
    """A 45 deg strip 3 across one of the hole's upright corners, too small to be a region (the
    sample's corner at x = +40, y = -17.5 mm kept one 3-4 mm across up its whole height). With the two
    walls known: the edge bands put its vertices onto the nearer wall, but the faces between them still
    cut the corner, and the re-extraction follows them (measured 1.0 off the box at the corner). With
    the corner given to the re-extraction it is sharp again (measured 0.024, bound 0.05). A convex
    edge (the top and a hole wall) is no corner."""
    from stages.mesh.planes.snap import corner_zones, edge_bands, flatten
    from stages.mesh.solid import remesh_solid
    from tests.stages.mesh.meshes import box_with_hole

    v, f, sdf = box_with_hole()
    v = v.copy()
    fill = (v[:, 0] - 20 + v[:, 1] - 12 < 3) & (v[:, 0] > 19.5) & (v[:, 1] > 11.5) & (v[:, 0] < 40) & (v[:, 1] < 28)
    v[fill, :2] += 0.5 * (3 - (v[fill, 0] - 20 + v[fill, 1] - 12))[:, None]
    planes = _box_planes(v, f, 0.5)
    assert not any(abs(abs(p["normal"][0]) - np.sqrt(0.5)) < 0.1 for p in planes)  # no region of its own
    wall_x = next(i for i, p in enumerate(planes) if abs(p["normal"][0]) > 0.99 and abs(abs(p["offset"]) - 20) < 0.5)
    wall_y = next(i for i, p in enumerate(planes) if abs(p["normal"][1]) > 0.99 and abs(abs(p["offset"]) - 12) < 0.5)
    top = next(i for i, p in enumerate(planes) if abs(p["normal"][2]) > 0.99 and abs(abs(p["offset"]) - 20) < 0.5)
    trusted = [i in (wall_x, wall_y) for i in range(len(planes))]
    assert corner_zones(v, f, planes, [i in (wall_x, top) for i in range(len(planes))], 3.0) == []
    corners = corner_zones(v, f, planes, trusted, 3.0)
    assert len(corners) == 1
    snapped, _ = flatten(v, f, planes, 0.5, extra=edge_bands(v, f, planes, trusted, 3.0))

    def off_at_corner(vs):
        near = (vs[:, 0] > 19.5) & (vs[:, 1] > 11.5) & (vs[:, 0] < 23) & (vs[:, 1] < 15) & (vs[:, 2] > 3) \
            & (vs[:, 2] < 17)
        return np.abs(sdf(vs[near])).max()

    plain, _, _, _ = remesh_solid(snapped, f, np.full_like(v, 0.5), 0.5)
    sharp, _, _, info = remesh_solid(snapped, f, np.full_like(v, 0.5), 0.5, corners=corners)
    assert off_at_corner(plain) > 0.25 and off_at_corner(sharp) < 0.05
    assert info["corner_cells_flipped"] > 0


def test_upright_planes_near_parallel_or_square_to_the_sides_are_turned_onto_them():
    """Four box sides whose azimuths the fusion left 0.05-0.1 deg off square, a small wall the photos
    turned 0.7 deg (the sample's hole wall), and a wall at 30 deg, which is no side's."""
    from stages.mesh.planes.square import square_planes

    def wall(deg, area, centre):
        a = np.radians(deg)
        n = np.array([np.cos(a), np.sin(a), 0.0])
        c = np.asarray(centre, np.float64)
        return {"normal": n, "offset": float(n @ c), "centre": c, "area": area}

    sides = [wall(0.1, 40.0, [60, 0, 20]), wall(90.05, 54.0, [0, 45, 20]), wall(180.08, 40.0, [-60, 0, 20]),
             wall(270.1, 54.0, [0, -45, 20])]
    hole = wall(0.7 + 180, 16.0, [-10, 0, 20])
    slanted = wall(30.0, 10.0, [40, 30, 20])
    planes = sides + [hole, slanted]
    turned = square_planes(planes, 1.0)
    dominant = np.degrees(np.arctan2(planes[0]["normal"][1], planes[0]["normal"][0]))
    assert abs(dominant - 0.1) < 1e-9  # the area-weighted median, modulo 90 deg (the mean: 0.13)
    for p, k in zip(planes[:5], [0, 1, 2, 3, 2]):
        want = np.radians(dominant + 90 * k)
        assert np.allclose(p["normal"], [np.cos(want), np.sin(want), 0.0], atol=1e-12)
    assert abs(turned[4] - 0.6) < 1e-6
    assert turned[5] == 0.0 and np.allclose(planes[5]["normal"][:2], [np.cos(np.radians(30)), np.sin(np.radians(30))])
    # each keeps its place at the centre of its faces
    assert abs(planes[4]["normal"] @ planes[4]["centre"] - planes[4]["offset"]) < 1e-12


def test_a_lump_fused_onto_a_region_does_not_lean_its_plane():
    """A flat 60 x 40 grid with 0.03 of noise and a lump 0.5 high over a tenth of it, in one corner:
    within the tolerance, so in the region (the sample's 8 mm block in a hole corner was). The core
    refit trims by the median residual, so the plane stays level (measured 0.002 deg; trimmed by the
    RMS, which the lump itself inflates, it leaned 0.23 deg)."""
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.arange(61.0), np.arange(41.0))
    z = rng.normal(0, 0.03, x.shape) + 0.5 * ((x > 60 * (1 - np.sqrt(0.1))) & (y > 40 * (1 - np.sqrt(0.1))))
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    idx = np.arange(61 * 41).reshape(41, 61)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    planes = find_planes(v, f, 1.0, 30.0)
    big = max(planes, key=lambda p: p["area"])
    assert big["area"] > 0.9 * 60 * 40
    tilt = np.degrees(np.arccos(min(1.0, abs(big["normal"][2]))))
    assert tilt < 0.05


def _domed_grid(height, radius=0.12, n=24, half=0.4):
    """The plane z = 0 as a grid about the origin with a dome of ``height`` (0: none) in its middle."""
    s = np.linspace(-half, half, n + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    r2 = (a ** 2 + b ** 2).ravel() / radius ** 2
    v = np.c_[a.ravel(), b.ravel(), height * np.clip(1 - r2, 0, None)]
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    q = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    return v, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def _render_mesh(c2w, v, f, ss=2):
    """A mesh as a grey image, ray cast (2x2 supersampled), its texture a band-limited pattern of the
    3-D point (the dome shows its own texture, not the plane's under it); misses are 0."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    img = np.zeros((H, W))
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    for a in (np.arange(ss) + 0.5) / ss:
        for b in (np.arange(ss) + 0.5) / ss:
            d = np.stack([uu + a, vv + b, np.ones_like(uu, float)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ c2w[:3, :3].T
            rays = np.concatenate([np.broadcast_to(c2w[:3, 3], d.shape), d], 1).astype(np.float32)
            t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
            X = c2w[:3, 3] + np.where(np.isfinite(t), t, 0)[:, None] * d
            tex = texture(X, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])) + 0.05 * np.sin(2 * np.pi * X[:, 2] / 0.05)
            img += (np.where(np.isfinite(t), tex, 0.0) / ss ** 2).reshape(H, W)
    return img.astype(np.float32)


def test_relief_enclosed_by_a_region_is_found_and_one_rising_past_the_limit_is_not():
    from stages.mesh.planes.find import enclosed_relief

    v, f = _domed_grid(0.08)
    planes = find_planes(v, f, 0.01, 15.0, 0.0)
    p = max(planes, key=lambda p: p["area"])
    near = reach(v, f, p, 0.02)
    found = enclosed_relief(v, f, p, near, 0.12)
    dome = v[:, 2] > 0.02
    assert len(found) == 1 and set(found[0]) == set(np.nonzero(dome)[0])
    # with a lower limit its top rises past it: what is left is joined to that, a wall rising from the face
    assert enclosed_relief(v, f, p, near, 0.05) == []


@pytest.mark.parametrize("real", [True, False])
def test_relief_the_photos_show_is_kept_and_a_lump_they_do_not_is_not(real):
    """A dome 0.08 high (2 pixels of parallax between the views) on a textured plane, in the mesh;
    in the photos only where it is ``real``. The photos agree with the dome where it is there (measured
    NCC 0.994 at the mesh's depth against 0.689 at the plane's) and with the plane where it is not
    (0.998 against 0.688)."""
    from stages.mesh.planes.find import enclosed_relief

    v, f = _domed_grid(0.08)
    shown = (v, f) if real else _domed_grid(0.0)
    c2ws = [look_at(np.array([0.35 * np.cos(a), 0.35 * np.sin(a), 1.0]), (0.0, 0.0, 0.0))
            for a in np.radians([0, 60, 120, 180, 240, 300])]
    views = [pp.View(K, c2w, _render_mesh(c2w, *shown)) for c2w in c2ws]
    planes = find_planes(v, f, 0.01, 15.0, 0.0)
    p = max(planes, key=lambda p: p["area"])
    relief = enclosed_relief(v, f, p, reach(v, f, p, 0.02), 0.12)[0]
    seen = pp.relief_seen(views, v, f, p, relief)
    assert seen["pairs"] >= 6 and seen["pixels"] > 500, seen
    if real:
        assert seen["ncc_surface"] > seen["ncc_plane"] + 0.05
    else:
        assert seen["ncc_plane"] > seen["ncc_surface"] + 0.05
