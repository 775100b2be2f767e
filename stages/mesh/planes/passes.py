"""Planes found and snapped, then found and snapped again after each re-extraction as a solid
(mesh.planes.snap_passes), kept only while the result is a valid solid."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..export import solid_check
from ..solid import remesh_solid
from ..topology import surface_area
from .find import plane_residuals
from .photos import PhotoPlanes, placed
from .snap import flatten_mesh


def relief_records(info: dict, k: int) -> list[dict]:
    """The reliefs flatten_mesh's photos judged (not those too few pixels see), with their pass and plane."""
    return [{"pass": k, "normal": p["normal"], "offset": p["offset"], **r} for p in info["planes"]
            for r in (p["from_photos"] or {}).get("relief", []) if "skipped" not in r]


def relief_note(records: list[dict]) -> str:
    """The log's words for the reliefs the photos judged (relief_records)."""
    snapped = sum(r["flattened"] for r in records)
    kept = len(records) - snapped
    if not records:
        return ""
    return (f"; {snapped} lump(s) or pit(s) the photos do not show snapped onto their plane"
            + (f", {kept} they show kept" if kept else ""))


@dataclass
class PlaneSnap:
    """One capture's settings for finding and snapping planes (flatten_mesh's arguments but the mesh),
    in the cleanup's frame and SfM units."""

    tol: float
    max_angle_deg: float
    min_area_fraction: float
    points: np.ndarray | None
    band: float
    square_deg: float
    photo: PhotoPlanes | None
    reach: float
    on_ground: bool

    @classmethod
    def from_config(cls, cfg, voxel: float, points, levelled: bool, views, on_ground: bool) -> "PlaneSnap":
        """``points``: the SfM points in the cleanup's frame (used with mesh.planes.from_points);
        ``levelled``: z is up from a known ground (planes squared to it); ``views``: the photos in that
        frame (planes placed by them with mesh.planes.photometric)."""
        photo = (PhotoPlanes(views, cfg.planes.photo_span_voxels * voxel, cfg.planes.photo_tilt_deg,
                             cfg.planes.square_photo_deg, cfg.planes.square_photo_ncc,
                             cfg.planes.relief_voxels * voxel, cfg.planes.relief_photo_ncc)
                 if views and cfg.planes.photometric else None)
        return cls(cfg.planes.tolerance_voxels * voxel, cfg.planes.max_angle_deg, cfg.planes.min_area_fraction,
                   points if cfg.planes.from_points else None, cfg.ground_band_voxels * voxel,
                   cfg.planes.square_deg if levelled else 0.0, photo, cfg.planes.photo_reach, on_ground)

    def snap(self, v, f, col):
        """flatten_mesh of (v, f, col) with these settings: (v, f, col, figures)."""
        return flatten_mesh(v, f, col, self.tol, self.max_angle_deg, self.min_area_fraction * surface_area(v, f),
                            self.points, self.band, self.square_deg, self.photo, photo_reach=self.reach,
                            on_ground=self.on_ground)


def first_pass(v, f, col, snap: PlaneSnap, log=None):
    """Planes found on the fused surface and snapped: (v, f, col, figures, concave corners of the known
    planes, for the re-extraction)."""
    v, f, col, info = snap.snap(v, f, col)
    corners = info.pop("_corners")
    info["relief_tested"] = relief_records(info, 1)
    if log:
        log(f"[mesh] {len(info['planes'])} planar region(s) flattened, {info['vertices_moved']} vertices moved"
            + relief_note(info["relief_tested"]))
    return v, f, col, info, corners


def later_passes(v, f, col, snap: PlaneSnap, passes: int, cell: float, min_component_fraction: float,
                 levelled: bool, info: dict, log=None):
    """The re-extraction re-meshes the snapped faces (scatter 0.05-0.16 % of the diagonal on the sample)
    and only now shows the regions the fused surface was too rough to yield (the sample's through-hole
    walls): find and snap once more, and re-extract again (the snap folds faces at the creases), kept
    only while it is a solid. Each pass starts from a smoother surface, so the photos see cleaner
    regions. Passes 2 .. ``passes``; ``info`` (the first pass's figures) gains ``second_pass`` (the
    last pass's) and the reliefs each kept pass judged. Returns (v, f, col)."""
    for k in range(1, max(int(passes), 1)):
        if k > 1 and not info["second_pass"]["from_photos"]:
            break  # without planes the photos placed, a pass more changes nothing
        v2, f2, c2, again = snap.snap(v, f, col)
        v2, f2, c2, _ = remesh_solid(v2, f2, c2, cell, min_component_fraction, levelled, again.pop("_corners"),
                                     snap.on_ground)
        check = solid_check(v2, f2)
        # the last pass's figures (mesh.json keeps the key "second_pass")
        info["second_pass"] = {
            "pass": k + 1, "planes": len(again["planes"]), "vertices_moved": again["vertices_moved"],
            "vertices_lifted_onto_ground": again["vertices_lifted_onto_ground"], "corners": again["corners"],
            "from_points": sum(p["from_points"] is not None for p in again["planes"]),
            "from_photos": sum(placed(p["from_photos"]) for p in again["planes"]),
            "regions": [{key: p[key] for key in ("normal", "offset", "area", "faces", "rms_before", "from_points",
                                                 "from_photos")} for p in again["planes"]],
            "max_move": again["max_move"], "valid_solid": check["valid_solid"], "kept": bool(check["valid_solid"])}
        judged = relief_records(again, k + 1)
        if check["valid_solid"]:  # over the passes: a lump snapped in one is gone from the next
            info["relief_tested"] += judged
            v, f, col = v2, f2, c2
        if log:
            log(f"[mesh] after re-extraction {k}, {len(again['planes'])} planar region(s) snapped again"
                + (f" ({info['second_pass']['from_photos']} placed by the photos)" if snap.photo else "")
                + relief_note(judged)
                + ("" if check["valid_solid"] else ": not kept, the result would not be a valid solid"))
    return v, f, col


def residuals_as_exported(v, f, info: dict, tol: float) -> None:
    """Each plane's rms_after: its region's distance from it as the exported surface has it (edges
    bevelled at one cell by the re-extraction), in place."""
    for p, rms in zip(info["planes"], plane_residuals(v, f, info["planes"], tol)):
        p["rms_after"] = rms
