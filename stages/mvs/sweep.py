"""A view's depth from the photos alone: a plane sweep over the object box (vision/stereo.py)."""
from __future__ import annotations


import numpy as np



def sweep_view(cfg, index: int, grays: list, cams: list, box: np.ndarray, centre: np.ndarray, min_std: float):
    """Depth of view ``index`` from the photos alone: a plane sweep over where each pixel's ray crosses
    the object box (see vision.stereo), kept where the best score reaches ``min_score``. With
    ``coarse_factor`` f > 1 the sweep runs on images f times smaller (f^2 fewer pixels, f fewer
    planes), and each depth is then refined at full size along its ray (vision.photoconsistency).
    Returns (z (H,W), score (H,W), figures)."""
    import cv2

    from vision import photoconsistency, stereo

    c = cams[index]
    K, c2w = np.asarray(c["K"], np.float64), np.asarray(c["c2w"], np.float64)
    H, W = grays[index].shape
    src = photoconsistency.choose_sources([cc["c2w"] for cc in cams], index, centre, cfg.sources)
    f = max(1, int(cfg.coarse_factor))
    Hc, Wc = max(8, H // f), max(8, W // f)

    def small(j):
        g = grays[j] if f == 1 else cv2.resize(grays[j], (Wc, Hc), interpolation=cv2.INTER_AREA)
        Kj = np.asarray(cams[j]["K"], np.float64)
        return g, (Kj if f == 1 else np.diag([Wc / W, Hc / H, 1.0]) @ Kj), np.asarray(cams[j]["c2w"], np.float64)

    g0, K0, _ = small(index)
    z_near, z_far = stereo.ray_box_depths(K0, c2w, Hc, Wc, box)
    hit = z_far > z_near
    if not hit.any() or not src:
        return (np.zeros((H, W)), np.full((H, W), stereo.NO_SCORE, np.float32),
                {"sources": len(src), "source_index": [int(j) for j in src], "planes": 0})
    focal = float(np.sqrt(K0[0, 0] * K0[1, 1]))
    planes = stereo.depth_planes(float(z_near[hit].min()), float(z_far[hit].max()), focal, cfg.step_px)
    z, score = stereo.plane_sweep(g0, K0, c2w, [small(j) for j in src], planes, cfg.patch_radius,
                                  cfg.top_k, min_std, z_near, z_far, cfg.aggregate_radius)
    figures = {"sources": len(src), "source_index": [int(j) for j in src], "planes": int(len(planes)), "coarse_factor": f,
               "judged_fraction": round(float((score > stereo.NO_SCORE).mean()), 4)}
    keep = score >= cfg.min_score
    if f > 1:
        # back to full size: each coarse depth searched again along its own ray, +-2 coarse steps
        # every judged coarse depth shapes the windows; only the kept ones are asked for
        z_up = cv2.resize(z.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        judged = cv2.resize((score > stereo.NO_SCORE).astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        z_up = np.where(judged > 1 - 1e-6, z_up, 0.0)  # bilinear would mix in the 0 of unjudged pixels
        wanted = cv2.resize(keep.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        coarse_step = np.log1p(cfg.step_px / focal)
        steps = np.linspace(-2 * coarse_step, 2 * coarse_step, 4 * f + 1)
        sources = [(grays[j], np.asarray(cams[j]["K"], np.float64), np.asarray(cams[j]["c2w"], np.float64))
                   for j in src]
        z, score = stereo.depth_map_sweep(grays[index], K, c2w, sources, z_up, steps, cfg.patch_radius,
                                          cfg.top_k, min_std, wanted)
        keep = score >= cfg.min_score
    return np.where(keep, z, 0.0), score, figures
