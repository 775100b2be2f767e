"""Stage `mesh`: the fused surface repaired, closed, flattened where it is flat, made a solid, put in
metric units and a levelled frame, and exported for MeshLab and CAD.

Artifacts in OUT/mesh/:
  mesh.ply        binary PLY with vertex colours (units in a header comment)
  mesh.obj        Wavefront OBJ (units in a comment line)
  mesh.stl        binary STL (units in the 80-byte header)
  mesh_cad.*, mesh.step  with mesh.target_faces: the decimated copy and its STEP solid
  mesh.json       figures, units, scale source, and output_from_world (4x4 similarity: SfM frame -> file)
  transforms.json the cameras in the mesh's frame and units (nerfstudio convention, undistorted images)
  textured/       with mesh.texture.enabled: mesh.obj + mesh.mtl + mesh_albedo.png (UVs by xatlas,
                  colours from the photos), mesh.glb with the same texture; holdout/<stem>.png the
                  mesh textured from the training photos alone | the held-out photo

The frame: with --poses the files stay in those cameras' frame (mesh.frame auto), scaled to mesh.units;
without, levelled (the marker or ground plane z = 0, else the principal axes).

Scale, in order of preference: metric --poses; ArUco markers of known size, triangulated with the
recovered cameras; a known distance between two markers or two pixel points. Without one the mesh stays
in SfM units.

The steps, in run order, one module each: scale.py (metric scale), frame.py (levelling), repair.py,
closing.py (Poisson, onto the ground (ground.py), holes), planes/ (find, square, photos, snap, passes),
solid.py (the re-extraction as a solid), export.py (files and measures), texture.py (the
textured copy, judged on the held-out photos), cad.py (the CAD copy, STEP);
topology.py holds the face geometry and connectivity they share.
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext, StageError
from vision.geometry import apply_transform

from .cad import cad_copy
from .closing import cap_holes, choose_closing, close_by_poisson, close_onto_ground, fill_small_loops
from .export import UNIT_PER_METRE, export_mesh, mesh_measures, nerfstudio_transforms, stl_check
from .frame import level_before_cleanup, level_by_principal_axes, sparse_points
from .ground import mask_see_through
from .planes import passes as plane_passes
from .planes.passes import PlaneSnap
from .planes.photos import load_views
from .repair import despike, repair, smooth_and_budget
from .scale import metric_scale, steps_in_units
from .solid import reextract
from .texture import textured_export
from .topology import boundary_loops

NAME = "mesh"
VERSION = 24
REQUIRES = ("sfm", "rays", "nerf", "fuse")
SECTION = "mesh"


# ------------------------------------------------------------------------------------------ stage


def clean_mesh(vertices, triangles, colours, cfg, log=None, ground=None, poisson_voxel: float | None = None,
               voxel: float | None = None, points=None, levelled: bool = False, views=None):
    """The fused surface to the exported one, in the cleanup's frame: repair, closing (Poisson, onto the
    ground, holes capped), smoothing and the face budget, planes snapped, the re-extraction as a solid
    and the later plane passes, needle tips moved back. Returns (vertices, triangles, colours, steps).

    ``ground``: (rim_tol, spacing, see_through) in a frame whose z = 0 is the ground the object stands
    on: the underside is closed onto it (close_to_ground) before the remaining holes are capped.
    ``poisson_voxel``: close the surface with a screened Poisson reconstruction at about this voxel
    instead (for an object seen from all around with no ground to close onto).
    ``voxel``: the fusion's voxel; with mesh.solid_remesh a closed result is re-extracted on a grid of
    mesh.solid_cell_voxels of it (remesh_solid), so that no face crosses another.
    ``points``: the SfM points in this frame; with mesh.planes.from_points the snapped planes are
    refitted to those on them (planes_from_points).
    ``levelled``: z is up from a known ground; with mesh.planes.square_deg near-upright and near-level
    planes are squared to it (square_planes).
    ``views``: the photos with their cameras in this frame (planes.photos.View); with
    mesh.planes.photometric the snapped planes are placed where the photos agree (refine_planes)."""
    ms, steps = repair(vertices, triangles, colours, cfg)
    if poisson_voxel is not None and ground is None:
        steps["poisson"] = close_by_poisson(ms, cfg, poisson_voxel, log)
    if ground is not None:
        ms, steps["ground"] = close_onto_ground(ms, cfg, ground, log)
    if cfg.max_hole_edges > 0:
        steps["faces_added_closing_holes"] = cap_holes(ms, cfg.max_hole_edges, log)
    v, f, col = smooth_and_budget(ms, cfg, steps)
    if cfg.max_hole_edges > 0:
        v, f, col, steps["faces_added_fan_fill"] = fill_small_loops(v, f, col, int(cfg.max_hole_edges))
    corners, snap = [], None  # concave corners of known planes, for the re-extraction
    on_ground = "ground" in steps and "skipped" not in steps["ground"]  # the underside closed onto z = 0
    if voxel and cfg.planes.flatten and len(f):
        snap = PlaneSnap.from_config(cfg, voxel, points, levelled, views, on_ground)
        v, f, col, steps["planes"], corners = plane_passes.first_pass(v, f, col, snap, log)
    if voxel and cfg.solid_remesh and len(f) and not boundary_loops(len(v), f):
        v, f, col, steps["solid_remesh"], cell = reextract(v, f, col, cfg, voxel, levelled, corners, on_ground, log)
        if snap is not None:
            v, f, col = plane_passes.later_passes(v, f, col, snap, cfg.planes.snap_passes, cell,
                                                  cfg.min_component_fraction, levelled, steps["planes"], log)
    if cfg.despike_angle_deg > 0 and len(f):
        v, steps["despike"] = despike(v, f, cfg.despike_angle_deg)
        if log and steps["despike"]["vertices_moved"]:
            log(f"[mesh] {steps['despike']['vertices_moved']} needle tip(s) or pit(s) moved onto their neighbours")
    if "planes" in steps and "solid_remesh" in steps:
        plane_passes.residuals_as_exported(v, f, steps["planes"], cfg.planes.tolerance_voxels * voxel)
    return v, f, col, steps


def run(ctx: StageContext) -> dict:
    import open3d as o3d

    cfg, log = ctx.config, ctx.log
    sfm_dir, rays_dir, fuse_dir = ctx.inputs["sfm"], ctx.inputs["rays"], ctx.inputs["fuse"]
    src = o3d.io.read_triangle_mesh(str(fuse_dir / "tsdf_mesh.ply"))
    v, f = np.asarray(src.vertices, np.float64), np.asarray(src.triangles, np.int64)
    col = np.asarray(src.vertex_colors, np.float64) if src.has_vertex_colors() else np.full_like(v, 0.7)
    if len(f) == 0:
        raise StageError(f"{fuse_dir / 'tsdf_mesh.ply'} has no faces; rerun `fuse` with a larger voxel")
    cams = json.loads((rays_dir / "cameras.json").read_text())
    pose_source = json.loads((sfm_dir / "manifest.json").read_text()).get("figures", {}).get("pose_source", "sfm")
    centres = np.array([np.asarray(c["c2w_world"])[:3, 3] for c in cams])
    voxel = json.loads((fuse_dir / "fuse.json").read_text())["voxel_size_sfm"]
    loaded: list[np.ndarray] = []

    def sfm_points() -> np.ndarray:  # read once, by whichever step needs them first
        if not loaded:
            loaded.append(sparse_points(sfm_dir))
        return loaded[0]

    # 1. metric scale
    metres_per_unit, scale_source, scale_info, markers = metric_scale(cfg, cams, rays_dir, sfm_dir, pose_source, log)
    units = cfg.units if metres_per_unit is not None else "sfm"
    unit_scale = metres_per_unit * UNIT_PER_METRE[cfg.units] if metres_per_unit is not None else 1.0
    log(f"[mesh] scale from {scale_source}" + (f": {metres_per_unit:.6g} m per SfM unit, exported in {units}"
                                                if metres_per_unit is not None else ": arbitrary (SfM units)"))

    # 2. the frame: levelled by the marker plane (or the surface's flat rim) before the cleanup, which then
    # knows the ground; without one, by the cleaned mesh's principal axes after it (step 5)
    frame_from_world, levelled_by = level_before_cleanup(cfg, markers, v, f, centres, voxel, sfm_points, unit_scale,
                                                         units, scale_info, log)
    levelled = levelled_by in ("marker plane", "rim plane")

    # 3. closing: which way
    ground = None
    if levelled and cfg.close_to_ground:
        ground = (cfg.ground_rim_voxels * voxel, voxel, mask_see_through(cams, rays_dir, np.linalg.inv(frame_from_world)))
    closing, why = choose_closing(cfg.closing, levelled_by if ground is not None else None, centres, v)
    log(f"[mesh] closing: {closing} ({why})")

    # 4. repair, closing, planes, solid (clean_mesh), in the levelled SfM-unit frame
    points = apply_transform(frame_from_world, sfm_points()) if cfg.planes.flatten and cfg.planes.from_points else None
    views = (load_views(cams, rays_dir / "images", frame_from_world)
             if cfg.planes.flatten and cfg.planes.photometric else None)
    v, f, col, steps = clean_mesh(apply_transform(frame_from_world, v), f, col, cfg, log, ground,
                                  poisson_voxel=voxel if closing == "poisson" else None, voxel=voxel, points=points,
                                  levelled=levelled, views=views)
    steps["closing"] = {"method": closing, "why": why}
    steps_in_units(steps, unit_scale)
    v = apply_transform(np.linalg.inv(frame_from_world), v)
    if len(f) == 0:
        raise StageError("cleanup removed every face (the fused surface was only small pieces); "
                         "lower mesh.min_component_fraction or check the depth previews")

    # 5. the output frame: the given cameras' (mesh.frame input) or levelled (or by the principal axes), in
    # the exported units
    frame = cfg.frame if cfg.frame != "auto" else ("input" if pose_source != "sfm" else "levelled")
    if frame == "input" and pose_source == "sfm":
        raise StageError("mesh.frame=input needs the cameras given with --poses; these were recovered by SfM")
    if frame == "input":  # the cleanup may have levelled by a ground; the files do not move
        frame_from_world = np.eye(4)
    elif cfg.level and levelled_by == "none":
        frame_from_world, levelled_by = level_by_principal_axes(v, centres), "principal axes"
    output_from_world = np.diag([unit_scale] * 3 + [1.0]) @ frame_from_world
    v_out = apply_transform(output_from_world, v)

    # 6. export and figures
    files = export_mesh(ctx.out_dir, v_out, f, col, units)
    (ctx.out_dir / "transforms.json").write_text(json.dumps(
        nerfstudio_transforms(cams, output_from_world, "../rays/images/"), indent=1))
    figures = mesh_measures(v_out, f)
    figures["stl_check"] = stl_check(ctx.out_dir / files["stl"])
    if not figures["stl_check"]["valid_solid"]:
        c = figures["stl_check"]
        log(f"[mesh] warning: mesh.stl as a CAD program reads it is not a valid solid (closed {c['closed']}, "
            f"manifold edges {c['edge_manifold']}, vertices {c['vertex_manifold']}, "
            f"{c['self_intersecting_faces']} self-intersecting faces)")

    # 7. the textured copy, judged on the held-out photos
    if cfg.texture.enabled:
        from stages.rays.split import read_split

        from .export import units_note

        _, held = read_split(rays_dir)
        field_dir = ctx.inputs["nerf"] / "holdout" if "nerf" in ctx.inputs else None
        files_m = 1.0 / UNIT_PER_METRE[units] if units in UNIT_PER_METRE else 1.0
        try:
            figures["texture"] = textured_export(ctx.out_dir, v, v_out, f, col, cams, rays_dir, held, field_dir,
                                                 cfg.texture, files_m, units_note(units), log, ctx.device)
        except Exception as e:  # noqa: BLE001 - the texture is a copy: its failure must not cost the mesh
            import shutil

            shutil.rmtree(ctx.out_dir / "textured", ignore_errors=True)
            log(f"[mesh] warning: no textured copy ({type(e).__name__}: {e}); the vertex-coloured files are complete")
            figures["texture"] = {"skipped": f"{type(e).__name__}: {e}"}
        files.update(figures["texture"].get("files", {}))

    # 8. the CAD copy
    if cfg.target_faces > 0:  # a right-sized copy for CAD; the full mesh stays beside it
        figures["cad"] = cad_copy(ctx.out_dir, v_out, f, col, cfg, units, log)
        if cfg.texture.enabled and "files" in figures.get("texture", {}):
            import open3d as o3d

            from .export import units_note
            from .texture import textured_cad_copy

            cad = o3d.io.read_triangle_mesh(str(ctx.out_dir / "mesh_cad.ply"))
            try:  # its own atlas: the decimation made new faces
                figures["cad"]["texture"] = textured_cad_copy(
                    ctx.out_dir, np.asarray(cad.vertices, np.float64), np.asarray(cad.triangles, np.int64),
                    np.linalg.inv(output_from_world), cams, rays_dir, cfg.texture, units_note(units))
                files.update({f"cad_{k}": v for k, v in figures["cad"]["texture"]["files"].items()})
            except Exception as e:  # noqa: BLE001 - the CAD copy's files are complete without it
                log(f"[mesh] warning: no texture for the CAD copy ({type(e).__name__}: {e})")
    figures.update({"units": units, "scale_source": scale_source, "metres_per_sfm_unit": metres_per_unit,
                    "frame": frame, "levelled_by": levelled_by, "cleanup": steps, "files": files,
                    "markers": {str(k): m["views"] for k, m in markers.items()},
                    "output_from_world": output_from_world.tolist(), **scale_info})
    (ctx.out_dir / "mesh.json").write_text(json.dumps(figures, indent=1))
    log(f"[mesh] {figures['vertices']} vertices, {figures['faces']} faces, watertight {figures['watertight']}, "
        f"{figures['components']} piece(s); bbox {np.round(figures['bbox_size'], 3).tolist()} {units}")
    return figures
