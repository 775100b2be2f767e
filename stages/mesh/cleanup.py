"""pymeshlab cleanup: duplicates, small pieces, non-manifold repair, hole closing, decimation (the solid
re-extraction and the crossing repair are in solid.py)."""
from __future__ import annotations


import numpy as np

from .ground import close_to_ground
from .solid import remesh_solid, remove_crossing_faces
from .topology import boundary_loops, largest_component_faces, surface_area


def poisson_depth(extent: float, voxel: float, lo: int = 5, hi: int = 10) -> int:
    """Octree depth whose cells are about 1.5 fusion voxels across ``extent``: finer adds no detail the
    fused surface has (measured on a walnut: depth 8 and 9 give the same Chamfer, 9 takes 60 % longer)."""
    import math

    return int(min(hi, max(lo, math.ceil(math.log2(max(extent / max(1.5 * voxel, 1e-12), 2.0))))))


def poisson_surface(ms, depth: int, log=None, trim_distance: float = 0.0) -> dict:
    """Replace the current mesh with the screened Poisson surface of its vertices and normals: one
    closed surface through what was fused, smooth where nothing was (the top and underside no camera
    saw, holes where no view agreed on a depth). Colours come from the nearest input vertex."""
    import pymeshlab as ml
    from scipy.spatial import cKDTree

    m = ms.current_mesh()
    src_v, src_c = m.vertex_matrix().copy(), m.vertex_color_matrix()[:, :3].copy()
    ms.compute_normal_per_vertex()
    faces_before = m.face_number()
    # one thread: with its default 16 the surface's vertex order changes from run to run (so did the
    # planes found on it, and the CAD mesh), and on 2 cores it took 40-69 s where one thread takes 3 s
    ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), pointweight=4.0, preclean=True, threads=1)
    out = ms.current_mesh()
    v, f = out.vertex_matrix().copy(), out.face_matrix().copy()
    distance, nearest = cKDTree(src_v).query(v, workers=-1)
    rgba = np.concatenate([src_c[nearest], np.ones((len(v), 1))], 1)
    info = {"octree_depth": int(depth), "faces_in": int(faces_before), "faces_out": int(len(f))}
    if trim_distance > 0:
        # where no fused surface is near, Poisson invents a dome (the unseen top and underside): cut it
        # out and let the hole capping close it with the least surface instead
        unsupported = np.all(distance[f] > trim_distance, axis=1)
        f = f[~unsupported]
        info["faces_trimmed"] = int(unsupported.sum())
    ms.clear()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f, v_color_matrix=rgba))
    if trim_distance > 0:
        ms.meshing_remove_unreferenced_vertices()
    if log:
        log(f"[mesh] closed by a screened Poisson surface (octree depth {depth}): {info['faces_out']} faces")
    return info


def _relief_records(info: dict, k: int) -> list[dict]:
    """The reliefs flatten_mesh's photos judged (not those too few pixels see), with their pass and plane."""
    return [{"pass": k, "normal": p["normal"], "offset": p["offset"], **r} for p in info["planes"]
            for r in (p["from_photos"] or {}).get("relief", []) if "skipped" not in r]


def _relief_note(records: list[dict]) -> str:
    """The log's words for the reliefs the photos judged (_relief_records)."""
    snapped = sum(r["flattened"] for r in records)
    kept = len(records) - snapped
    if not records:
        return ""
    return (f"; {snapped} lump(s) or pit(s) the photos do not show snapped onto their plane"
            + (f", {kept} they show kept" if kept else ""))


def clean_mesh(vertices, triangles, colours, cfg, log=None, ground=None, poisson_voxel: float | None = None,
               voxel: float | None = None, points=None, levelled: bool = False, views=None):
    """pymeshlab cleanup: duplicates, degenerate faces, small pieces, non-manifold edges, small holes,
    optional Taubin smoothing, decimation. Returns (vertices, triangles, colours, steps).

    ``ground``: (rim_tol, spacing, see_through) in a frame whose z = 0 is the ground the object stands
    on: the underside is closed onto it (close_to_ground) before the remaining holes are capped.
    ``poisson_voxel``: close the surface with a screened Poisson reconstruction at about this voxel
    instead (for an object seen from all around with no ground to close onto).
    ``voxel``: the fusion's voxel; with mesh.solid_remesh a closed result is re-extracted on a grid of
    mesh.solid_cell_voxels of it (remesh_solid), so that no face crosses another.
    ``points``: the SfM points in this frame; with mesh.planes_from_points the snapped planes are
    refitted to those on them (planes_from_points).
    ``levelled``: z is up from a known ground; with mesh.plane_square_deg near-upright and near-level
    planes are squared to it (square_planes).
    ``views``: the photos with their cameras in this frame (photo_planes.View); with
    mesh.planes_photometric the snapped planes are placed where the photos agree (refine_planes)."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    rgba = np.concatenate([np.asarray(colours, np.float64), np.ones((len(vertices), 1))], 1)
    ms.add_mesh(ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32),
                        v_color_matrix=rgba))
    steps = {"faces_in": int(len(triangles))}
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    largest = largest_component_faces(ms)
    min_faces = max(1, int(cfg.min_component_fraction * largest))
    before = ms.current_mesh().face_number()
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=min_faces, removeunref=True)
    steps["faces_in_small_pieces_removed"] = before - ms.current_mesh().face_number()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    if poisson_voxel is not None and ground is None:
        extent = float(np.max(np.ptp(ms.current_mesh().vertex_matrix(), axis=0)))
        steps["poisson"] = poisson_surface(ms, poisson_depth(extent, poisson_voxel), log,
                                           cfg.poisson_trim_voxels * poisson_voxel)
        # the reconstruction can leave bubbles of its own: keep the main surface
        largest = largest_component_faces(ms)
        ms.meshing_remove_connected_component_by_face_number(
            mincomponentsize=max(1, int(cfg.min_component_fraction * largest)), removeunref=True)
    if ground is not None:
        # what the fusion frayed below the ground goes: a rim that dips under z = 0 would have its band
        # to the ground fold back up through the surface (the sample's STL: ~1 100 crossing faces)
        ms.compute_selection_by_condition_per_vertex(condselect="z < 0")
        if ms.current_mesh().selected_vertex_number():
            ms.meshing_remove_selected_vertices()
            ms.meshing_remove_unreferenced_vertices()
            largest = largest_component_faces(ms)  # the cut can leave crumbs along the ground
            ms.meshing_remove_connected_component_by_face_number(
                mincomponentsize=max(1, int(cfg.min_component_fraction * largest)), removeunref=True)
        m = ms.current_mesh()
        gv, gf, gc, info = close_to_ground(m.vertex_matrix(), m.face_matrix(), m.vertex_color_matrix()[:, :3],
                                           *ground)
        steps["ground"] = info
        if "skipped" in info:
            if log:
                log(f"[mesh] underside not closed onto the ground: {info['skipped']}; capping holes instead")
        else:
            ms = ml.MeshSet()
            ms.add_mesh(ml.Mesh(vertex_matrix=gv, face_matrix=gf.astype(np.int32),
                                v_color_matrix=np.concatenate([gc, np.ones((len(gv), 1))], 1)))
            if log:
                log(f"[mesh] underside closed onto the ground: {info['ground_loops']} rim(s) on it, "
                    f"{info['through_loops']} through-hole rim(s) extended down to it")
    if cfg.max_hole_edges > 0:
        before = ms.current_mesh().face_number()
        # new faces must not stay selected, or a later quadric decimation silently does nothing; a
        # second pass without the self-intersection test closes the few tiny holes the first refuses
        for self_check in (True, False, False, False):
            if not self_check:  # what is left is usually a non-manifold rim: repair it, then retry
                ms.meshing_repair_non_manifold_edges()
                ms.meshing_repair_non_manifold_vertices()
            try:
                ms.meshing_close_holes(maxholesize=int(cfg.max_hole_edges), newfaceselected=False,
                                       selfintersection=self_check)
            except ml.PyMeshLabException as e:  # a non-manifold rim: keep the holes, say so
                if log:
                    log(f"[mesh] warning: holes not closed ({e})")
            if ms.get_topological_measures()["boundary_edges"] == 0:
                break
        steps["faces_added_closing_holes"] = ms.current_mesh().face_number() - before
    if cfg.smooth_steps > 0:
        ms.apply_coord_taubin_smoothing(stepsmoothnum=int(cfg.smooth_steps))
    if cfg.max_faces and ms.current_mesh().face_number() > cfg.max_faces:
        # preservetopology: without it a collapse can pinch two sheets into one edge (a walnut's Poisson
        # surface came out of decimation with non-manifold edges and no longer watertight)
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(cfg.max_faces), preservenormal=True,
                                                    preservetopology=True, optimalplacement=True, autoclean=True)
        steps["decimated_to"] = ms.current_mesh().face_number()
        if ms.get_topological_measures()["non_two_manifold_edges"] > 0:
            ms.meshing_repair_non_manifold_edges()
            ms.meshing_repair_non_manifold_vertices()
            if cfg.max_hole_edges > 0:
                ms.meshing_close_holes(maxholesize=int(cfg.max_hole_edges), newfaceselected=False, selfintersection=False)
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    col = m.vertex_color_matrix()[:, :3] if m.has_vertex_color() else np.full((m.vertex_number(), 3), 0.7)
    v, f = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    if cfg.max_hole_edges > 0:
        v, f, col, added = fill_small_loops(v, f, col, int(cfg.max_hole_edges))
        steps["faces_added_fan_fill"] = added
    corners = []  # concave corners of known planes, for the re-extraction
    on_ground = "ground" in steps and "skipped" not in steps["ground"]  # the underside closed onto z = 0
    if voxel and cfg.flatten_planes and len(f):
        from .photo_planes import PhotoPlanes
        from .planes import flatten_mesh

        area = surface_area(v, f)
        plane_points = points if cfg.planes_from_points else None
        band = cfg.ground_band_voxels * voxel
        square_deg = cfg.plane_square_deg if levelled else 0.0
        photo = (PhotoPlanes(views, cfg.plane_photo_span_voxels * voxel, cfg.plane_photo_tilt_deg,
                             cfg.plane_square_photo_deg, cfg.plane_square_photo_ncc,
                             cfg.plane_relief_voxels * voxel, cfg.plane_relief_photo_ncc)
                 if views and cfg.planes_photometric else None)
        v, f, col, steps["planes"] = flatten_mesh(v, f, col, cfg.plane_tolerance_voxels * voxel,
                                                  cfg.plane_max_angle_deg, cfg.plane_min_area_fraction * area,
                                                  plane_points, band, square_deg, photo,
                                                  photo_reach=cfg.plane_photo_reach, on_ground=on_ground)
        corners = steps["planes"].pop("_corners")
        steps["planes"]["relief_tested"] = _relief_records(steps["planes"], 1)
        if log:
            log(f"[mesh] {len(steps['planes']['planes'])} planar region(s) flattened, "
                f"{steps['planes']['vertices_moved']} vertices moved" + _relief_note(steps["planes"]["relief_tested"]))
    if voxel and cfg.solid_remesh and len(f) and not boundary_loops(len(v), f):
        # cells no finer than max_faces allows: marching cubes gives about 2 faces per cell of area
        area = surface_area(v, f)
        cell = cfg.solid_cell_voxels * voxel
        if cfg.max_faces:  # about 3 faces per cell of area (measured on robovision's bumpy surfaces)
            cell = max(cell, float(np.sqrt(3.0 * area / cfg.max_faces)))
        vs, fs, cs, info = remesh_solid(v, f, col, cell, cfg.min_component_fraction, levelled, corners,
                                       on_ground)
        if cfg.max_faces and len(fs) > 1.1 * cfg.max_faces:  # the estimate was short: once more, coarser
            cell *= float(np.sqrt(len(fs) / cfg.max_faces))
            vs, fs, cs, info = remesh_solid(v, f, col, cell, cfg.min_component_fraction, levelled, corners,
                                       on_ground)
        v, f, col, steps["solid_remesh"] = vs, fs, cs, info
        if log:
            log(f"[mesh] re-extracted as the boundary of the enclosed volume (cell {cell:.4g}): "
                f"{len(f)} faces, {steps['solid_remesh']['seconds']} s")
        if "planes" in steps:
            # the re-extraction re-meshes the snapped faces (scatter 0.05-0.16 % of the diagonal on the
            # sample) and only now shows the regions the fused surface was too rough to yield (the
            # sample's through-hole walls): find and snap once more, and re-extract again (the snap folds
            # faces at the creases: 713 crossing faces on the sample), kept only while it is a solid. Each
            # pass starts from a smoother surface, so the photos see cleaner regions (mesh.plane_snap_passes)
            from .export import solid_check
            from .photo_planes import placed

            for k in range(1, max(int(cfg.plane_snap_passes), 1)):
                if k > 1 and not steps["planes"]["second_pass"]["from_photos"]:
                    break  # without planes the photos placed a pass more changes nothing (0.157 -> 0.155 %)
                area = surface_area(v, f)
                v2, f2, c2, again = flatten_mesh(v, f, col, cfg.plane_tolerance_voxels * voxel, cfg.plane_max_angle_deg,
                                                 cfg.plane_min_area_fraction * area, plane_points, band, square_deg, photo,
                                                 photo_reach=cfg.plane_photo_reach, on_ground=on_ground)
                v2, f2, c2, _ = remesh_solid(v2, f2, c2, cell, cfg.min_component_fraction, levelled,
                                             again.pop("_corners"), on_ground)
                check = solid_check(v2, f2)
                # the last pass's figures (mesh.json keeps the key "second_pass")
                steps["planes"]["second_pass"] = {
                    "pass": k + 1, "planes": len(again["planes"]), "vertices_moved": again["vertices_moved"],
                    "vertices_lifted_onto_ground": again["vertices_lifted_onto_ground"], "corners": again["corners"],
                    "from_points": sum(p["from_points"] is not None for p in again["planes"]),
                    "from_photos": sum(placed(p["from_photos"]) for p in again["planes"]),
                    "regions": [{key: p[key] for key in ("normal", "offset", "area", "faces", "rms_before", "from_points",
                                                         "from_photos")} for p in again["planes"]],
                    "max_move": again["max_move"], "valid_solid": check["valid_solid"], "kept": bool(check["valid_solid"])}
                judged = _relief_records(again, k + 1)
                if check["valid_solid"]:  # over the passes: a lump snapped in one is gone from the next
                    steps["planes"]["relief_tested"] += judged
                if check["valid_solid"]:
                    v, f, col = v2, f2, c2
                if log:
                    log(f"[mesh] after re-extraction {k}, {len(again['planes'])} planar region(s) snapped again"
                        + (f" ({steps['planes']['second_pass']['from_photos']} placed by the photos)" if photo else "")
                        + _relief_note(judged)
                        + ("" if check["valid_solid"] else ": not kept, the result would not be a valid solid"))
    if cfg.despike_angle_deg > 0 and len(f):
        v, steps["despike"] = despike(v, f, cfg.despike_angle_deg)
        if log and steps["despike"]["vertices_moved"]:
            log(f"[mesh] {steps['despike']['vertices_moved']} needle tip(s) or pit(s) moved onto their neighbours")
    if "planes" in steps and "solid_remesh" in steps:
        from .planes import plane_residuals

        # the planes as the exported surface has them (edges bevelled at one cell)
        for p, rms in zip(steps["planes"]["planes"], plane_residuals(v, f, steps["planes"]["planes"],
                                                                      cfg.plane_tolerance_voxels * voxel)):
            p["rms_after"] = rms
    return v, f, col, steps


def _corner_angle_sums(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per vertex of (v, f), the sum of its faces' corner angles there, in radians (a zero-area
    corner adds 0)."""
    angles = np.zeros(len(v))
    for k in range(3):
        a, b, c = f[:, k], f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        u, w = v[b] - v[a], v[c] - v[a]
        # atan2 of |u x w| and u.w: exact for the near-flat corners a plain arccos of the cosine rounds off
        np.add.at(angles, a, np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.einsum("ij,ij->i", u, w)))
    return angles


def vertex_angle_sums(vertices, triangles) -> np.ndarray:
    """Per vertex, the sum of its faces' corner angles there, in degrees, pooled over the vertices at
    the same position (marching cubes repeats a vertex where the surface passes through a grid point):
    360 on a flat or folded sheet, less at a cone's tip (270 at a cube's corner); 0 on no face."""
    positions, position = np.unique(np.asarray(vertices, np.float64), axis=0, return_inverse=True)
    position = position.ravel()
    return np.degrees(_corner_angle_sums(positions, position[np.asarray(triangles, np.int64)]))[position]


def despike(vertices, triangles, max_angle_sum_deg: float, rounds: int = 5):
    """Move each vertex off the rim whose corner angles sum under ``max_angle_sum_deg`` (a needle tip or
    a pit one vertex wide) to the centroid of its edge neighbours, and again for the tips that move
    uncovers, up to ``rounds`` times; vertices at one position move together, to their neighbours'
    centroid. Returns (vertices, {"vertices_moved", "rounds", "max_move"})."""
    import scipy.sparse as sp

    v = np.array(vertices, np.float64)
    positions, position = np.unique(v, axis=0, return_inverse=True)
    position = position.ravel()
    n = len(positions)
    fp = position[np.asarray(triangles, np.int64)]  # the mesh welded by position
    edges = np.sort(np.concatenate([fp[:, [0, 1]], fp[:, [1, 2]], fp[:, [2, 0]]]), axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64).tocsr()
    valence = np.asarray(adjacency.sum(axis=1)).ravel()
    candidate = np.zeros(n, bool)
    candidate[fp.ravel()] = True
    # a rim's vertices sum to 180 or less where the surface is open: not tips
    key, count = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
    candidate[np.concatenate([key[count == 1] // n, key[count == 1] % n])] = False
    moved = np.zeros(n, bool)
    max_move, done = 0.0, 0
    for done in range(1, rounds + 1):
        sharp = np.nonzero(candidate & (np.degrees(_corner_angle_sums(positions, fp)) < max_angle_sum_deg))[0]
        if not len(sharp):
            done -= 1
            break
        target = (adjacency[sharp] @ positions) / valence[sharp, None]
        max_move = max(max_move, float(np.linalg.norm(target - positions[sharp], axis=1).max()))
        positions[sharp] = target
        moved[sharp] = True
    out = v.copy()  # the others bit for bit
    moved_vertices = moved[position]
    out[moved_vertices] = positions[position[moved_vertices]]
    return out, {"vertices_moved": int(moved_vertices.sum()), "rounds": done, "max_move": max_move}


def decimate(vertices, triangles, colours, target_faces: int, samples: int = 200_000, weld: bool = True):
    """A copy of the mesh with about ``target_faces`` faces (quadric edge collapse keeping the boundary,
    the normals' orientation and the topology; with pymeshlab's planar quadric only where the collapse
    without it leaves crossing faces), and how far it
    deviates from the full mesh: Hausdorff distance sampled both ways (max of the two, mean of the
    two), in the mesh's units and as a fraction of its diagonal. ``weld``: merge the vertices at one
    position first (off only to reproduce what an unwelded input does)."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    rgba = np.concatenate([np.clip(np.asarray(colours, np.float64), 0, 1), np.ones((len(vertices), 1))], 1)
    full = ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32),
                   v_color_matrix=rgba)
    ms.add_mesh(full)
    # vertices at one position and the zero-area faces between them (marching cubes through exact grid
    # zeros) read to the collapse as seams: a box with a hole lost 1.6 cells off its edges, 0.0 welded
    if weld:
        ms.meshing_remove_duplicate_vertices()
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    full = ml.Mesh(vertex_matrix=m.vertex_matrix(), face_matrix=m.face_matrix(), v_color_matrix=m.vertex_color_matrix())
    variant, repaired, attempts = None, None, []
    if len(triangles) > target_faces:
        from .export import solid_check

        # the first collapse that comes back from a float32 STL crossing nowhere, manifold, and closed
        # where the input was: neither quadric setting is safe alone (the planar quadric bridged a box's
        # through-hole; without it the sample's CAD mesh had 72 crossing faces, with it 2; 3 % more or
        # fewer faces gave the same)
        closed_in = ms.get_topological_measures()["boundary_edges"] == 0

        def collapse(target: int, planar: bool) -> None:
            ms.set_current_mesh(0)
            ms.add_mesh(full)
            ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), preserveboundary=True,
                                                        preservenormal=True, preservetopology=True,
                                                        planarquadric=planar, optimalplacement=True, autoclean=True)

        found = False
        for variant in (False, True):
            collapse(target_faces, variant)
            m = ms.current_mesh()
            check = solid_check(m.vertex_matrix(), m.face_matrix())
            attempts.append({"planar_quadric": variant, **{k: check[k] for k in (
                "closed", "edge_manifold", "vertex_manifold", "self_intersecting_faces")}})
            found = check["edge_manifold"] and check["vertex_manifold"] and \
                check["self_intersecting_faces"] == 0 and (check["closed"] or not closed_in)
            if found:
                break
        if not found:  # every try crossed somewhere: cut those faces out and refill
            variant = True
            collapse(target_faces, variant)
            repaired = remove_crossing_faces(ms)
            left = ms.current_mesh().face_number()
            opened = closed_in and ms.get_topological_measures()["boundary_edges"] > 0
            if left < 0.5 * target_faces or opened:
                # the repair cut out more than it could refill (an unwelded box with a hole came back as
                # one face): the collapse with the fewest crossings, which the STL check then reports
                variant = min(attempts, key=lambda a: a["self_intersecting_faces"])["planar_quadric"]
                collapse(target_faces, variant)
                repaired = {**repaired, "rejected": f"the repair left {left} faces of the {target_faces} asked"
                                                    + (", with holes in a closed mesh" if opened else "")}
    m = ms.current_mesh()
    v, f, c = m.vertex_matrix().copy(), m.face_matrix().copy(), m.vertex_color_matrix()[:, :3].copy()
    cur = ms.current_mesh_id()
    diag = float(np.linalg.norm(np.ptp(np.asarray(vertices, np.float64), axis=0)))
    # pymeshlab drops the samples farther than maxdist (by default half the diagonal): at the whole
    # diagonal none can be
    reach = ml.PercentageValue(100)
    there = ms.get_hausdorff_distance(sampledmesh=cur, targetmesh=0, samplevert=True, sampleface=True, samplenum=samples,
                                      maxdist=reach)
    back = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=cur, samplevert=True, sampleface=True, samplenum=samples,
                                     maxdist=reach)
    info = {"faces": int(len(f)), "faces_full": int(len(triangles)), "planar_quadric": variant,
            "crossing_faces_repaired": repaired, "attempts": attempts,
            "deviation_max": float(max(there["max"], back["max"])),
            "deviation_mean": float(0.5 * (there["mean"] + back["mean"]))}
    info.update({"deviation_max_rel_diagonal": info["deviation_max"] / diag,
                 "deviation_mean_rel_diagonal": info["deviation_mean"] / diag})
    return v, f, c, info


def fill_small_loops(vertices, triangles, colours, max_edges: int):
    """Close the boundary loops pymeshlab left (it refuses some rims) with a fan around each loop's
    centroid, oriented against the loop's own faces. Loops longer than ``max_edges`` stay open. A rim
    vertex where two loops touch is shared by both fans: every edge then has two faces, though that
    vertex stays a pinch."""
    f = np.asarray(triangles, np.int64)
    loops = boundary_loops(len(vertices), f)
    if not loops:
        return vertices, triangles, colours, 0
    v, c, new_faces = list(np.asarray(vertices)), list(np.asarray(colours)), []
    for loop in loops:
        if len(loop) < 3 or len(loop) > max_edges:
            continue
        centre = len(v)
        v.append(np.mean([vertices[i] for i in loop], 0))
        c.append(np.mean([colours[i] for i in loop], 0))
        new_faces += [[loop[(i + 1) % len(loop)], loop[i], centre] for i in range(len(loop))]
    if not new_faces:
        return vertices, triangles, colours, 0
    return np.array(v), np.concatenate([f, np.array(new_faces)]), np.array(c), len(new_faces)
