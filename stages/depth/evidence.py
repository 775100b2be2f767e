"""The field's depths against the mvs stage's, judged by the photos on the views the field never saw:
for each held-out view, both depth maps scored as they are (no search) against the training photos
nearest to it, the figures the report gives beside the choice of what is fused."""
from __future__ import annotations

import numpy as np

from vision import photoconsistency
from vision.geometry import pixel_footprint


def compare_on_held_out(held: list[int], train: list[int], field_z: dict, mvs_z: dict, grays: list, work: list,
                        centre: np.ndarray, min_std: list, cfg) -> dict | None:
    """``held``/``train``: indices into ``grays``/``work`` (the depth stage's views); ``field_z``/``mvs_z``:
    index -> (H,W) camera-z map, 0 where none. Per source: the fraction of each held-out view's pixels with
    a depth the photos confirm (NCC >= depth.refine_min_score), and, on the pixels both sources have, each
    one's median NCC and how often they agree within two pixel footprints. None without a held-out view."""
    offsets = photoconsistency.patch_offsets(cfg.refine_patch_radius, 1)
    c2ws = [work[i]["c2w"] for i in train]
    per_view = []
    for h in held:
        if h not in field_z or h not in mvs_z:
            continue
        # judges: the training photos nearest in direction (the field fit those, never this one)
        order = photoconsistency.choose_sources(c2ws + [work[h]["c2w"]], len(train), centre, cfg.refine_sources)
        judges = [train[j] for j in order]
        K, c2w = np.asarray(work[h]["K"], np.float64), np.asarray(work[h]["c2w"], np.float64)
        sources = [(grays[j], np.asarray(work[j]["K"], np.float64), np.asarray(work[j]["c2w"], np.float64))
                   for j in judges]
        scores = {name: photoconsistency.depth_map_scores(grays[h], K, c2w, z[h], sources, offsets, cfg.refine_top_k,
                                                          min_std[h])
                  for name, z in (("field", field_z), ("mvs", mvs_z))}
        judged = {k: s > photoconsistency.NO_SCORE for k, s in scores.items()}
        both = judged["field"] & judged["mvs"]
        row = {k: float(((s >= cfg.refine_min_score) & judged[k]).mean()) for k, s in scores.items()}
        row["shared"] = float(both.mean())
        if both.any():
            zf, zm = field_z[h][both], mvs_z[h][both]
            footprint = pixel_footprint(np.median(zm), K)
            row["agree"] = float((np.abs(zf - zm) <= 2.0 * footprint).mean())
            row["ncc_field"], row["ncc_mvs"] = float(np.median(scores["field"][both])), float(np.median(scores["mvs"][both]))
        per_view.append(row)
    if not per_view:
        return None

    def mean(key):
        vals = [r[key] for r in per_view if key in r]
        return round(float(np.mean(vals)), 4) if vals else None

    return {"views": len(per_view), "confirmed_fraction_field": mean("field"), "confirmed_fraction_mvs": mean("mvs"),
            "shared_fraction": mean("shared"), "agree_fraction": mean("agree"),
            "median_ncc_shared_field": mean("ncc_field"), "median_ncc_shared_mvs": mean("ncc_mvs")}
