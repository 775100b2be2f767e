"""The frame the cleanup works in: levelled on the marker plane (refined by the SfM points on the
ground) or on the fused surface's own flat open rim before it, by the principal axes after it."""
from __future__ import annotations

import numpy as np

from vision.geometry import apply_transform, fit_plane, frame_from_axes

from .ground import refine_ground_plane, rim_plane


def sparse_points(sfm_dir) -> np.ndarray:
    """(N,3) SfM points seen in three or more photos (world frame); empty without a sparse model."""
    import pycolmap

    model = sfm_dir / "sparse" / "0"
    if not (model / "points3D.bin").exists() and not (model / "points3D.txt").exists():
        return np.zeros((0, 3))
    rec = pycolmap.Reconstruction(str(model))
    pts = [p.xyz for p in rec.points3D.values() if p.track.length() >= 3]
    return np.asarray(pts, np.float64).reshape(-1, 3)


def level_before_cleanup(cfg, markers: dict, v: np.ndarray, f: np.ndarray, centres: np.ndarray, voxel: float,
                         sfm_points, unit_scale: float, units: str, figures: dict, log):
    """The cleanup's frame (4x4, z up from the ground) and what levelled it: the marker plane (z = 0,
    z towards the cameras; refined by the SfM points on the ground with mesh.ground_from_points), or
    without markers the fused surface's own flat open rim ('rim plane'), else ('none') the identity.
    ``sfm_points()`` gives the SfM points when asked; what was measured goes into ``figures``."""
    up_hint = centres.mean(0) - v.mean(0)
    if cfg.level and markers:
        pts = np.concatenate([m["corners"] for m in markers.values()])
        origin, normal, rms = fit_plane(pts)
        normal = normal if np.dot(normal, up_hint) >= 0 else -normal
        figures["marker_plane_rms"] = rms
        if cfg.ground_from_points:
            refined = refine_ground_plane(origin, normal, sfm_points(), cfg.ground_band_voxels * voxel)
            if refined is None:
                figures["ground_from_points"] = ("kept the marker plane: the SfM points near it give no one "
                                                 "plane (under 100 of them, or tilted or moved too far)")
            else:
                origin, normal, info = refined
                # lengths in the exported mesh's units
                figures["ground_from_points"] = {**info, **{k: info[k] * unit_scale for k in ("shift", "band", "rms")}}
                log(f"[mesh] ground plane refined by {info['points']} SfM points: moved "
                    f"{info['shift'] * unit_scale:+.3f} {units} and tilted {info['tilt_deg']:.2f} deg from the marker plane")
        first = markers[min(markers)]["corners"]
        return frame_from_axes(origin, normal, first[1] - first[0]), "marker plane"
    if cfg.level and cfg.close_to_ground and cfg.closing == "auto":
        rim = rim_plane(v, f, centres, voxel)
        if rim is not None:  # no marker, but the surface's own flat open rim says where the ground was
            figures["rim_plane"] = rim[3]
            return frame_from_axes(*rim[:3]), "rim plane"
    return np.eye(4), "none"


def level_by_principal_axes(v: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """A frame for a mesh no ground levelled: its principal axes, z towards the cameras, the lowest
    point on z = 0."""
    origin = 0.5 * (v.min(0) + v.max(0))
    _, _, Vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
    normal = Vt[2] if np.dot(Vt[2], centres.mean(0) - v.mean(0)) >= 0 else -Vt[2]
    frame_from_world = frame_from_axes(origin, normal, Vt[0])
    frame_from_world[2, 3] -= apply_transform(frame_from_world, v)[:, 2].min()
    return frame_from_world
