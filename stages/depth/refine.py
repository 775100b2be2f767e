"""Each rendered depth moved along its ray to where the photos agree best: a per-pixel plane sweep
of patches (vision/photoconsistency.py) in a narrow range about the field's depth."""
from __future__ import annotations


import numpy as np

from vision.geometry import pixel_footprint


def refine_view(cfg, z: np.ndarray, ok: np.ndarray, index: int, grays: list, cams: list, centre: np.ndarray,
                min_std: float = 0.01):
    """Photometric sweep of view ``index``'s valid depths along their rays, over ``cfg.refine_search_px``:
    the rendered surface moved whole with windows that follow it (``refine_search`` 'surface',
    vision.stereo.depth_map_sweep) or a fronto-parallel patch about each pixel moved alone ('ray',
    vision.photoconsistency.sweep_depth). Returns the new z map, the winning scores and figures for the
    report. A depth is kept only where at least ``refine_top_k`` views agree (a source that cannot judge
    scores NO_SCORE in the mean); a patch is textureless below ``min_std`` (the depth stage passes a
    multiple of the photo's own noise)."""
    from vision import photoconsistency

    c = cams[index]
    K = np.asarray(c["K"], np.float64)
    score = np.full(z.shape, photoconsistency.NO_SCORE, np.float32)
    rows, cols = np.nonzero(ok)
    src = photoconsistency.choose_sources([cc["c2w"] for cc in cams], index, centre, cfg.refine_sources)
    if len(rows) == 0 or not src:
        return z, score, {"refined_fraction": 0.0, "rejected_fraction": 0.0, "sources": len(src)}
    # one pixel footprint at the view's typical depth: the sweep's natural step
    footprint = pixel_footprint(np.median(z[ok]), K)
    offsets_px = np.arange(cfg.refine_search_px[0], cfg.refine_search_px[1] + 1e-9, cfg.refine_step_px)
    sources = [(grays[j], np.asarray(cams[j]["K"], np.float64), np.asarray(cams[j]["c2w"], np.float64)) for j in src]
    if cfg.refine_search == "surface":
        from vision import stereo

        # hypothesis k: the rendered surface moved along every ray by the same number of footprints (each
        # at its own depth), so that neighbours' scores at one k are of one surface and can be aggregated
        steps = np.log1p(offsets_px / float(np.sqrt(K[0, 0] * K[1, 1])))
        z_map, s_map = stereo.depth_map_sweep(
            np.asarray(grays[index], np.float32), K, np.asarray(c["c2w"], np.float64),
            [(np.asarray(g, np.float32), Kj, c2w) for g, Kj, c2w in sources], np.where(ok, z, 0.0), steps,
            cfg.refine_patch_radius, cfg.refine_top_k, min_std, ok, cfg.refine_aggregate_radius, grow_rim=True)
        z_best, s_best = z_map[rows, cols], s_map[rows, cols]
    else:
        pixels = np.stack([cols, rows], 1)
        z_best, s_best, _ = photoconsistency.sweep_depth(
            grays[index], K, np.asarray(c["c2w"], np.float64), pixels, z[rows, cols].astype(np.float64), sources,
            photoconsistency.patch_offsets(cfg.refine_patch_radius, 1), offsets_px * footprint, top_k=cfg.refine_top_k,
            min_std=min_std)
    use = s_best >= cfg.refine_min_score
    # judged and found wanting: no depth in the range looks like the photos (occluded, specular, or the
    # rendered depth is off by more than the range). Unjudged (textureless, seen by no source): the
    # rendered depth is all there is.
    reject = (s_best < cfg.refine_min_score) & (s_best > photoconsistency.NO_SCORE)
    out = z.copy()
    out[rows[use], cols[use]] = z_best[use]
    out[rows[reject], cols[reject]] = 0.0
    score[rows, cols] = s_best
    shift = np.abs(z_best[use] - z[rows[use], cols[use]]) / footprint
    return out, score, {"refined_fraction": round(float(use.mean()), 4),
                        "rejected_fraction": round(float(reject.mean()), 4), "sources": len(src),
                        "median_shift_px": round(float(np.median(shift)), 3) if use.any() else 0.0}
