"""The report's summary for people: what was made, how good it is, and what to do next, each line
from a measured figure of report.json, in words and with its unit.

Pure functions on the report's dict (and the camera centres, which the report page reads from
rays/cameras.json); the thresholds that decide an advice are named here, one constant each.
"""
from __future__ import annotations

import math

import numpy as np

ONE_SIDE_DEG = 100.0
"""Cameras whose directions from the object span less than this (the widest angle between two of
them) saw it from one side: the back is a guess."""
WEAK_FIELD_DB = 20.0
"""A held-out PSNR below this: the field does not reproduce photos it did not see."""
UNSEEN_FRACTION = 0.10
"""More of the textured surface than this seen by no photo: its colour is made up."""
DARK_GAIN = 2.0
"""The field trained at more than this times the photos' brightness: the photos are dark."""


def _fmt_len(x: float, units: str) -> str:
    return f"{x:.1f} {units}" if units in ("mm", "cm", "m") else f"{x:.3g} (SfM units)"


def camera_spread_deg(camera_centres, object_centre) -> float | None:
    """The widest angle (degrees) between the directions from the object's centre to two cameras."""
    c = np.asarray(camera_centres, np.float64)
    if len(c) < 2:
        return None
    d = c - np.asarray(object_centre, np.float64)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def made(report: dict) -> list[tuple[str, str]]:
    """What was made: the files, the size, the faces, closed or not."""
    m = report.get("mesh") or {}
    if not m:
        return []
    units = m.get("units", "sfm")
    size = m.get("bbox_size") or [0, 0, 0]
    rows = [("files", ", ".join(str(f) for f in (m.get("files") or {}).values())),
            ("size", " x ".join(_fmt_len(s, units) for s in size)),
            ("faces", f"{m.get('faces', 0):,}"),
            ("closed (watertight)", "yes" if m.get("watertight") else f"no: {m.get('boundary_loops', '?')} hole(s)"),
            ("pieces", str(m.get("components", "?")))]
    frame = m.get("frame")
    rows.append(("frame", "the cameras given with --poses" if frame == "input" else
                 f"levelled by {m.get('levelled_by', '?')}"))
    t = m.get("texture") or {}
    if t.get("atlas_size"):
        rows.append(("texture", f"{t['atlas_size']} x {t['atlas_size']} texels"))
    return rows


def quality(report: dict) -> list[tuple[str, str]]:
    """How good it is: the field's and the texture's held-out PSNR, the mesh error and the pose error
    where there is a truth, the SfM reprojection error."""
    rows = []
    nerf = report.get("nerf") or {}
    if nerf.get("holdout_psnr_db") is not None and math.isfinite(nerf["holdout_psnr_db"]):
        rows.append(("photos the field did not see, rendered (held-out PSNR)", f"{nerf['holdout_psnr_db']:.1f} dB"
                     + (f" (training photos {nerf['train_psnr_db']:.1f} dB)" if nerf.get("train_psnr_db") else "")))
    t = (report.get("mesh") or {}).get("texture") or {}
    if t.get("holdout_psnr_textured_db") is not None:
        rows.append(("the textured mesh from those photos' cameras (PSNR on its pixels)",
                     f"{t['holdout_psnr_textured_db']:.1f} dB (vertex colours {t.get('holdout_psnr_vertex_db', float('nan')):.1f} dB)"))
    depth = report.get("depth") or {}
    ev = depth.get("held_out_evidence")
    if ev:
        fused = ("the mvs stage's (the plane sweep's), the field's only in their holes" if depth.get("merge_mvs") == "fill"
                 else "per pixel, the one the photos score higher")
        rows.append(("depths in the mesh", f"{fused}. On the {ev['views']} held-out photos the training photos confirm "
                     f"the field's depth on {100 * ev['confirmed_fraction_field']:.1f} % of the pixels and the sweep's on "
                     f"{100 * ev['confirmed_fraction_mvs']:.1f} %; where both have one they agree within 2 pixels on "
                     f"{100 * (ev['agree_fraction'] or 0):.0f} %"
                     + (". The field's extra depths are photo-consistent but lie further from the measured surfaces "
                        "of the robovision suite, so the sweep's are fused (docs/decisions.md: depth.merge_mvs)"
                        if depth.get("merge_mvs") == "fill" else "")))
    err = (report.get("mesh") or {}).get("error") or {}
    if err.get("chamfer_rel_diagonal") is not None:
        rows.append(("mesh error against the truth (Chamfer distance)",
                     f"{100 * err['chamfer_rel_diagonal']:.2f} % of the object's diagonal"))
        if err.get("fscore") is not None:
            rows.append(("surface within 1 % of the diagonal of the truth (F-score)", f"{err['fscore']:.3f}"))
    sfm = report.get("sfm") or {}
    pe = sfm.get("pose_error") or {}
    if pe.get("rotation_error_deg_median") is not None:
        rows.append(("camera rotation error against the truth (median)", f"{pe['rotation_error_deg_median']:.3f} deg"))
    if sfm.get("reprojection_error_px") is not None:
        rows.append(("SfM reprojection error (mean)", f"{sfm['reprojection_error_px']:.2f} px"))
    return rows


def advice(report: dict, camera_centres=None, object_centre=None) -> list[tuple[str, str]]:
    """What to do next: (key, sentence), each present exactly when its figure says so."""
    out = []
    m = report.get("mesh") or {}
    sfm = report.get("sfm") or {}
    nerf = report.get("nerf") or {}
    if m and m.get("scale_source") == "none":
        out.append(("no_scale", "No metric scale was found, so the files are in SfM units (arbitrary). Put ArUco "
                    "markers of a known size beside the object (mesh.marker_size_mm), give a known distance "
                    "(mesh.known_distance_mm), or pass cameras in metres with --poses."))
    spread = camera_spread_deg(camera_centres, object_centre) if camera_centres is not None and object_centre is not None else None
    if spread is not None and spread < ONE_SIDE_DEG:
        out.append(("one_side", f"The cameras saw the object from one side only (at most {spread:.0f} deg apart, as "
                    "seen from it), so the mesh is a relief: its back is a guess. Walk around it and take photos "
                    "from every side."))
    unreg = sfm.get("unregistered") or []
    if unreg:
        total = sfm.get("images_total", len(unreg))
        names = ", ".join(map(str, unreg[:5])) + (" ..." if len(unreg) > 5 else "")
        out.append(("unregistered", f"{len(unreg)} of {total} photos could not be placed ({names}): they share too few "
                    "features with the rest. Take them with more overlap (every part of the object in three or "
                    "more photos)."))
    fpp = sfm.get("features_per_photo") or {}
    gain = nerf.get("exposure_gain") or 1.0
    if fpp.get("contrast_normalised") or gain > DARK_GAIN:
        why = ("features were found on contrast-normalised copies" if fpp.get("contrast_normalised")
               else f"the field was trained at {gain:.1f} times their brightness")
        out.append(("dark", f"The photos are dark or flat ({why}). More light or a longer exposure gives surer "
                    "cameras and truer colours."))
    if nerf.get("holdout_psnr_db") is not None and math.isfinite(nerf["holdout_psnr_db"]) and \
            nerf["holdout_psnr_db"] < WEAK_FIELD_DB:
        out.append(("weak_field", f"The radiance field reproduces the photos it did not see poorly "
                    f"({nerf['holdout_psnr_db']:.1f} dB held out): the renders and the colours are unreliable. "
                    "More photos with overlap, sharper ones, or a steadier light help."))
    if m and not m.get("watertight", True):
        out.append(("open", f"The mesh is open ({m.get('boundary_loops', '?')} hole(s)): a CAD solid or a 3-D print "
                    "needs a closed one. Photograph the unseen side, or raise mesh.max_hole_edges to cap larger holes."))
    if m and (m.get("components") or 1) > 1:
        out.append(("pieces", f"The mesh is in {m['components']} pieces: the photos did not join them. Photos of "
                    "what lies between them join them."))
    t = m.get("texture") or {}
    if t.get("unseen_face_area_fraction", 0.0) > UNSEEN_FRACTION:
        out.append(("unseen", f"{100 * t['unseen_face_area_fraction']:.0f} % of the surface was seen by no photo: "
                    "its texture is filled in from the neighbours. Photos from the sides it was not seen from cover it "
                    "(an underside closed onto the ground is never seen)."))
    return out
