"""Stage `mesh`: cleanup with pymeshlab, metric scale, levelling, export for CAD.

Artifacts in OUT/mesh/:
  mesh.ply        binary PLY with vertex colours (units in a header comment)
  mesh.obj        Wavefront OBJ (units in a comment line)
  mesh.stl        binary STL (units in the 80-byte header)
  mesh.json       figures, units, scale source, and output_from_world (4x4 similarity: SfM frame -> file)
  transforms.json the cameras in the mesh's frame and units (nerfstudio convention, undistorted images)

Scale, in order of preference: metric --poses; ArUco markers of known size, triangulated with the
recovered cameras; a known distance between two markers. Without one the mesh stays in SfM units.

The package: markers.py (scale), cleanup.py (pymeshlab repair, closing, decimation), solid.py (the
re-extraction as a solid, crossing faces), planes.py (planar regions, flattening), step.py (STEP), ground.py
(closing the underside onto the ground), export.py (measures, files); run() below ties them together.
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext, StageError
from vision.geometry import apply_transform, fit_plane, frame_from_axes

from . import step
from .cleanup import clean_mesh, decimate, fill_small_loops  # noqa: F401
from .export import UNIT_PER_METRE, export_cad_mesh, export_mesh, mesh_measures, nerfstudio_transforms, stl_check
from .ground import (close_to_ground, ground_outline, mask_see_through,  # noqa: F401
                     refine_ground_plane, rim_plane)
from .markers import detect_markers, known_distance_points_world, marker_scale, triangulate_markers  # noqa: F401

NAME = "mesh"
VERSION = 22
REQUIRES = ("sfm", "rays", "fuse")
SECTION = "mesh"


# ------------------------------------------------------------------------------------------ stage


def sparse_points(sfm_dir) -> np.ndarray:
    """(N,3) SfM points seen in three or more photos (world frame); empty without a sparse model."""
    import pycolmap

    model = sfm_dir / "sparse" / "0"
    if not (model / "points3D.bin").exists() and not (model / "points3D.txt").exists():
        return np.zeros((0, 3))
    rec = pycolmap.Reconstruction(str(model))
    pts = [p.xyz for p in rec.points3D.values() if p.track.length() >= 3]
    return np.asarray(pts, np.float64).reshape(-1, 3)


def _plane_in_units(p: dict, unit_scale: float) -> None:
    """A snapped plane's figures (flatten_mesh's) from SfM units into the exported mesh's, in place."""
    for k in ("offset", "mesh_fit_offset", "rms_before", "max_before", "rms_after_snap", "rms_after"):
        if p.get(k) is not None:
            p[k] *= unit_scale
    p["area"] *= unit_scale ** 2
    if p.get("from_points"):
        p["from_points"] = {**p["from_points"], **{k: p["from_points"][k] * unit_scale for k in ("shift", "band", "rms")}}
    if p.get("from_photos") and "shift" in p["from_photos"]:
        p["from_photos"] = {**p["from_photos"], "shift": p["from_photos"]["shift"] * unit_scale}
    if "box" in p:
        p["box"] = (np.asarray(p["box"]) * unit_scale).tolist()


def view_concentration(centres: np.ndarray, object_points: np.ndarray) -> float:
    """Length of the mean unit vector from the object's centre to the cameras: 0 for cameras all around
    it, 1 for cameras all on one side (a facade, a forward-facing capture)."""
    c = 0.5 * (np.min(object_points, 0) + np.max(object_points, 0))
    d = np.asarray(centres, np.float64) - c
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return float(np.linalg.norm(d.mean(0)))


def choose_closing(setting: str, ground: str | None, centres: np.ndarray, vertices: np.ndarray) -> tuple[str, str]:
    """'ground', 'poisson' or 'holes' for mesh.closing, and why. ``ground``: what gave the ground plane
    ('marker plane', or 'rim plane': the fused surface's own flat open rim), None without one."""
    if ground:
        return "ground", f"the {ground} gives the ground: the underside is closed onto it"
    if setting != "auto":
        return setting, "mesh.closing"
    r = view_concentration(centres, vertices)
    if r <= 0.7:
        return "poisson", f"cameras all around the object (view concentration {r:.2f}): one closed surface"
    return "holes", f"cameras on one side (view concentration {r:.2f}): an open scene, holes capped up to mesh.max_hole_edges"


def run(ctx: StageContext) -> dict:
    import open3d as o3d

    cfg = ctx.config
    sfm_dir, rays_dir, fuse_dir = ctx.inputs["sfm"], ctx.inputs["rays"], ctx.inputs["fuse"]
    src = o3d.io.read_triangle_mesh(str(fuse_dir / "tsdf_mesh.ply"))
    v, f = np.asarray(src.vertices, np.float64), np.asarray(src.triangles, np.int64)
    col = np.asarray(src.vertex_colors, np.float64) if src.has_vertex_colors() else np.full_like(v, 0.7)
    if len(f) == 0:
        raise StageError(f"{fuse_dir / 'tsdf_mesh.ply'} has no faces; rerun `fuse` with a larger voxel")
    cams = json.loads((rays_dir / "cameras.json").read_text())
    sfm_figures = json.loads((sfm_dir / "manifest.json").read_text()).get("figures", {})
    centres = np.array([np.asarray(c["c2w_world"])[:3, 3] for c in cams])

    # 1. metric scale
    markers = {}
    if cfg.marker_size_mm > 0 or (cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2):
        markers = triangulate_markers(cams, rays_dir / "images", cfg.marker_dictionary, cfg.marker_min_views, ctx.log)
        ctx.log(f"[mesh] ArUco markers triangulated: {sorted(markers) or 'none'}")
    scale_info: dict = {}
    if sfm_figures.get("pose_source", "sfm") != "sfm":
        metres_per_unit, scale_source = 1.0, "poses"
    elif cfg.marker_size_mm > 0 and markers:
        metres_per_unit, scale_info = marker_scale(markers, cfg.marker_size_mm / 1000.0)
        scale_source = "aruco"
    elif cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2 and all(
            i in markers for i in cfg.known_distance_ids):
        a, b = (markers[i]["corners"].mean(0) for i in cfg.known_distance_ids)
        metres_per_unit, scale_source = cfg.known_distance_mm / 1000.0 / float(np.linalg.norm(a - b)), "known_distance"
    elif cfg.known_distance_mm > 0 and cfg.known_distance_points:
        pts = known_distance_points_world(cfg.known_distance_points, sfm_dir, cams)
        d = float(np.linalg.norm(pts[0]["xyz"] - pts[1]["xyz"]))
        metres_per_unit, scale_source = cfg.known_distance_mm / 1000.0 / d, "known_distance"
        scale_info["known_points"] = [{"xyz_sfm": p["xyz"].tolist(), "reprojection_px": p["reprojection_px"]}
                                      for p in pts]
    else:
        metres_per_unit, scale_source = None, "none"
        if cfg.marker_size_mm > 0:
            ctx.log("[mesh] warning: no ArUco marker found in two or more views; the scale stays arbitrary")
    units = cfg.units if metres_per_unit is not None else "sfm"
    unit_scale = metres_per_unit * UNIT_PER_METRE[cfg.units] if metres_per_unit is not None else 1.0
    ctx.log(f"[mesh] scale from {scale_source}" + (f": {metres_per_unit:.6g} m per SfM unit, exported in {units}"
                                                    if metres_per_unit is not None else ": arbitrary (SfM units)"))

    loaded: list[np.ndarray] = []

    def sfm_points() -> np.ndarray:  # read once, by whichever step needs them first
        if not loaded:
            loaded.append(sparse_points(sfm_dir))
        return loaded[0]

    # 2. levelling by the marker plane (z = 0, z towards the cameras) before cleanup, which then knows
    # the ground; without markers, by the cleaned mesh's principal axes after it
    levelled_by = "none"
    R_T = np.eye(4)
    up_hint = centres.mean(0) - v.mean(0)
    voxel = json.loads((fuse_dir / "fuse.json").read_text())["voxel_size_sfm"]
    if cfg.level and markers:
        pts = np.concatenate([m["corners"] for m in markers.values()])
        origin, normal, rms = fit_plane(pts)
        normal = normal if np.dot(normal, up_hint) >= 0 else -normal
        scale_info["marker_plane_rms"] = rms
        if cfg.ground_from_points:
            refined = refine_ground_plane(origin, normal, sfm_points(), cfg.ground_band_voxels * voxel)
            if refined is None:
                scale_info["ground_from_points"] = ("kept the marker plane: the SfM points near it give no one "
                                                     "plane (under 100 of them, or tilted or moved too far)")
            else:
                origin, normal, info = refined
                # lengths in the exported mesh's units
                scale_info["ground_from_points"] = {**info, **{k: info[k] * unit_scale for k in ("shift", "band", "rms")}}
                ctx.log(f"[mesh] ground plane refined by {info['points']} SfM points: moved "
                        f"{info['shift'] * unit_scale:+.3f} {units} and tilted {info['tilt_deg']:.2f} deg from the marker plane")
        first = markers[min(markers)]["corners"]
        R_T = frame_from_axes(origin, normal, first[1] - first[0])
        levelled_by = "marker plane"
    elif cfg.level and cfg.close_to_ground and cfg.closing == "auto":
        rim = rim_plane(v, f, centres, voxel)
        if rim is not None:  # no marker, but the surface's own flat open rim says where the ground was
            R_T = frame_from_axes(*rim[:3])
            levelled_by = "rim plane"
            scale_info["rim_plane"] = rim[3]

    # 3. cleanup, in the levelled SfM-unit frame
    ground = None
    if levelled_by in ("marker plane", "rim plane") and cfg.close_to_ground:
        ground = (cfg.ground_rim_voxels * voxel, voxel, mask_see_through(cams, rays_dir, np.linalg.inv(R_T)))
    closing, why = choose_closing(cfg.closing, levelled_by if ground is not None else None, centres, v)
    ctx.log(f"[mesh] closing: {closing} ({why})")
    points = apply_transform(R_T, sfm_points()) if cfg.flatten_planes and cfg.planes_from_points else None
    views = None
    if cfg.flatten_planes and cfg.planes_photometric:
        from .photo_planes import load_views

        views = load_views(cams, rays_dir / "images", R_T)
    v, f, col, steps = clean_mesh(apply_transform(R_T, v), f, col, cfg, ctx.log, ground,
                                  poisson_voxel=voxel if closing == "poisson" else None, voxel=voxel, points=points,
                                  levelled=levelled_by in ("marker plane", "rim plane"), views=views)
    steps["closing"] = {"method": closing, "why": why}
    if "despike" in steps:
        steps["despike"]["max_move"] *= unit_scale
    if "planes" in steps:  # into the exported mesh's units
        planes = steps["planes"]
        planes["max_move"] *= unit_scale
        second = planes.get("second_pass", {})
        if second:
            second["max_move"] *= unit_scale
        for p in planes["planes"] + second.get("regions", []):
            _plane_in_units(p, unit_scale)
    v = apply_transform(np.linalg.inv(R_T), v)
    if len(f) == 0:
        raise StageError("cleanup removed every face (the fused surface was only small pieces); "
                         "lower mesh.min_component_fraction or check the depth previews")
    if cfg.level and levelled_by == "none":  # the lowest point sits on z = 0
        origin = 0.5 * (v.min(0) + v.max(0))
        _, _, Vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
        normal = Vt[2] if np.dot(Vt[2], centres.mean(0) - v.mean(0)) >= 0 else -Vt[2]
        R_T = frame_from_axes(origin, normal, Vt[0])
        R_T[2, 3] -= apply_transform(R_T, v)[:, 2].min()
        levelled_by = "principal axes"
    output_from_world = np.diag([unit_scale] * 3 + [1.0]) @ R_T
    v_out = apply_transform(output_from_world, v)

    # 4. export and figures
    files = export_mesh(ctx.out_dir, v_out, f, col, units)
    (ctx.out_dir / "transforms.json").write_text(json.dumps(
        nerfstudio_transforms(cams, output_from_world, "../rays/images/"), indent=1))
    figures = mesh_measures(v_out, f)
    figures["stl_check"] = stl_check(ctx.out_dir / files["stl"])
    if not figures["stl_check"]["valid_solid"]:
        c = figures["stl_check"]
        ctx.log(f"[mesh] warning: mesh.stl as a CAD program reads it is not a valid solid (closed {c['closed']}, "
                f"manifold edges {c['edge_manifold']}, vertices {c['vertex_manifold']}, "
                f"{c['self_intersecting_faces']} self-intersecting faces)")
    if cfg.target_faces > 0:  # a right-sized copy for CAD; the full mesh stays beside it
        vc, fc, cc, cad = decimate(v_out, f, col, cfg.target_faces)
        cad.update({k: mesh_measures(vc, fc)[k] for k in ("watertight", "edge_manifold", "components", "volume")})
        cad["files"] = export_cad_mesh(ctx.out_dir, vc, fc, cc, units)
        cad["stl_check"] = stl_check(ctx.out_dir / cad["files"]["stl"])
        if not cad["watertight"]:
            cad["step"] = {"skipped": "the CAD mesh is not closed: no solid to write"}
        elif step.available():
            cad["step"] = step.write_step(ctx.out_dir / "mesh.step", vc, fc, units,
                                          cfg.step_plane_tolerance * float(np.linalg.norm(np.ptp(vc, axis=0))))
            if "error" in cad["step"]:
                ctx.log(f"[mesh] warning: mesh.step not written: OpenCASCADE refused the CAD mesh ({cad['step']['error']})")
            else:
                ctx.log(f"[mesh] mesh.step: valid {cad['step']['valid']}, {cad['step']['faces']} faces "
                        f"({cad['step'].get('planar_faces', {}).get('planes', 0)} planar regions as one face each), volume "
                        f"{cad['step']['volume']:.6g} (mesh {cad['volume']:.6g}), {cad['step']['seconds']:.1f} s")
        else:
            cad["step"] = {"skipped": "OCP (cadquery-ocp) is not installed"}
        figures["cad"] = cad
        ctx.log(f"[mesh] CAD mesh: {cad['faces']} faces, deviation from the full mesh max "
                f"{100 * cad['deviation_max_rel_diagonal']:.3f} % / mean {100 * cad['deviation_mean_rel_diagonal']:.3f} % "
                "of the diagonal")
    figures.update({"units": units, "scale_source": scale_source, "metres_per_sfm_unit": metres_per_unit,
                    "levelled_by": levelled_by, "cleanup": steps, "files": files,
                    "markers": {str(k): m["views"] for k, m in markers.items()},
                    "output_from_world": output_from_world.tolist(), **scale_info})
    (ctx.out_dir / "mesh.json").write_text(json.dumps(figures, indent=1))
    ctx.log(f"[mesh] {figures['vertices']} vertices, {figures['faces']} faces, watertight {figures['watertight']}, "
            f"{figures['components']} piece(s); bbox {np.round(figures['bbox_size'], 3).tolist()} {units}")
    return figures
