"""Automatic object masks (``rays.mask_source: auto`` on a capture without the user's masks).

Per photo, GrabCut seeded by what the views already agree on (vision/segmentation.py): outside the
object box's outline is background; a pixel whose photo-consistent depth (the box sweep's, confirmed
by other views) lies inside the box is object, one whose depth lies beyond the box is background. (The
SfM points as seeds too made the masks worse: median IoU against DTU scan65's masks 0.80 -> 0.55; a
track of three photos is not a dense agreement.) Then the masks' visual hull: a photo's mask
is cut to the hull's outline there (what the other photos allow), and a photo whose mask comes out
empty, full-frame, or far from the hull's outline is dropped with a printed reason; it takes the
others' hull outline instead. No hull at all: no masks, and the capture goes on without them.

The photos are segmented at ``rays.mask_max_side`` pixels at most (GrabCut's time grows with the pixels;
its masks hardly sharpen beyond that) and the masks brought back to the views' size. (Carving the hull
again without the masks that disagree with it was measured: DTU 0.797 -> 0.795, the suite unchanged.)
"""
from __future__ import annotations

import time

import numpy as np

from vision import segmentation as seg
from vision import stereo


ON_PLANE_SIGMA, OFF_PLANE_SIGMA = 2.0, 2.5
"""A point within 2 sigma of the support plane is on it (background), one 2.5 sigma above it may seed the
object: wider bands cut the foot of an object whose sides share the ground's texture (the
ground_palette='object' scene: IoU 0.87 with 3 / 4 sigma, 0.91 with these)."""


def classify_points(world: np.ndarray, lo, hi, grown_lo, grown_hi, plane, dense: np.ndarray):
    """Per point: 1 object (inside the box [lo, hi], where the agreement is dense, off the support
    plane), 2 background (beyond the grown box, or on the support plane), 0 undecided."""
    label = np.zeros(len(world), np.int8)
    if len(world) == 0:
        return label
    inside = np.all((world >= lo) & (world <= hi), axis=1) & dense
    beyond = ~np.all((world >= grown_lo) & (world <= grown_hi), axis=1)
    if plane is not None:
        dist = world @ plane[0] + plane[1]
        sigma = plane[2]
        inside &= dist >= OFF_PLANE_SIGMA * sigma
        beyond |= dist < ON_PLANE_SIGMA * sigma
    label[inside] = 1
    label[beyond] = 2
    return label


def seed_pixels(world: np.ndarray, label: np.ndarray, K, c2w, shape: tuple):
    """(object, background) bool maps: the view's own confirmed points of each label, splatted."""
    H, W = shape
    out = []
    for want in (1, 2):
        uv, z = seg.project_points(world[label == want], K, c2w)
        out.append(seg.splat(uv[z > 0], H, W))
    return out[0], out[1]


def auto_masks(cfg, views: list, lo, hi, consistent, log=print):
    """(H,W) uint8 masks (255 object) for ``views`` (dicts with K, c2w world, rgb BGR, valid), or None
    when the hull is empty; and what was done, per view and in all, for rays.json."""
    import cv2

    t0 = time.perf_counter()
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    grown_lo, grown_hi = centre - half * (1 + cfg.box_margin), centre + half * (1 + cfg.box_margin)
    tolerance = cfg.mask_plane_tolerance * float(np.linalg.norm(grown_hi - grown_lo))
    cons = (np.zeros((0, 3)), np.zeros(0, np.int64)) if consistent is None else \
        (np.asarray(consistent[0], np.float64), np.asarray(consistent[1]))
    plane, record = None, {}
    if cfg.mask_support_plane and len(cons[0]):
        in_grown = np.all((cons[0] >= grown_lo) & (cons[0] <= grown_hi), axis=1)
        plane = seg.support_plane(cons[0][in_grown], np.stack([v["c2w"][:3, 3] for v in views]), tolerance)
        if plane is not None:
            # the object is what stands off the plane: its box is their dense cluster's
            above = in_grown & (cons[0] @ plane[0] + plane[1] >= OFF_PLANE_SIGMA * plane[2])
            cluster = stereo.dense_cluster_bounds(cons[0][above], np.stack([grown_lo, grown_hi]), 40, 0.1) \
                if above.sum() >= 50 else None
            share = float(np.mean(np.abs(cons[0][in_grown] @ plane[0] + plane[1]) < 3 * plane[2]))
            record["support_plane"] = {"normal": plane[0].round(5).tolist(), "offset": round(plane[1], 8),
                                       "sigma": round(plane[2], 8), "share_of_points": round(share, 3)}
            if cluster is not None:
                # the object stands on the plane: its box reaches down to it
                corners = seg.box_corners(cluster[0], cluster[1])
                foot = corners - np.outer(corners @ plane[0] + plane[1], plane[0])
                lo, hi = np.minimum(cluster[0], foot.min(0)), np.maximum(cluster[1], foot.max(0))
                centre, half = (lo + hi) / 2, (hi - lo) / 2
                grown_lo, grown_hi = centre - half * (1 + cfg.box_margin), centre + half * (1 + cfg.box_margin)
            log(f"[rays] automatic masks: the object stands on a plane holding {100 * share:.0f} % of the "
                "photo-consistent points; that plane is background")
    dense = seg.dense_members(cons[0], lo, hi, 32, 0.1)
    cons_label = classify_points(cons[0], lo, hi, grown_lo, grown_hi, plane, dense)
    first, small = [], []
    for i, v in enumerate(views):
        H, W = v["rgb"].shape[:2]
        s = min(1.0, cfg.mask_max_side / max(H, W))
        h, w = max(8, round(H * s)), max(8, round(W * s))
        sc = w / W
        K = np.diag([sc, h / H, 1.0]) @ v["K"]
        outline = seg.box_silhouette(K, v["c2w"], h, w, grown_lo, grown_hi)
        own = cons[1] == i
        world, label = cons[0][own], cons_label[own]
        obj_px, bg_px = seed_pixels(world, label, K, v["c2w"], (h, w))
        small_bgr = cv2.resize(v["rgb"], (w, h), interpolation=cv2.INTER_AREA)
        if cfg.mask_seed_sharpness > 0 and obj_px.any():
            # a wrong match on the blurred scenery behind a small object is confirmed as often as a
            # right one; it is not sharp
            sharp = seg.sharpness(cv2.cvtColor(small_bgr, cv2.COLOR_BGR2GRAY))
            obj_px &= sharp >= cfg.mask_seed_sharpness * float(np.median(sharp[obj_px]))
        labels = seg.seed_labels(outline, obj_px, bg_px, probable_radius_px=max(2, round(0.02 * max(h, w))))
        m = seg.grabcut(seg.feature_image(small_bgr), labels, cfg.mask_grabcut_iterations)
        first.append(seg.fill_holes(seg.largest_components(m)))
        small.append({"K": K, "c2w": v["c2w"], "shape": (h, w), "seeds": (int(obj_px.sum()), int(bg_px.sum()))})

    # the visual hull: masks that the other photos contradict lose what none of them allows
    per_view = [{"name": v["name"]} for v in views]
    usable = [i for i, m in enumerate(first) if 0.002 < m.mean() < 0.98]
    for i, m in enumerate(first):
        if i not in usable:
            per_view[i]["dropped"] = ("empty" if m.mean() <= 0.002 else "full frame") + " after GrabCut"
    hull_res = cfg.visual_hull_resolution
    hull = np.zeros((0, 3))
    if len(usable) >= 2:
        hull, voxel = seg.carve_hull([first[i] for i in usable], [small[i]["K"] for i in usable],
                                     [small[i]["c2w"] for i in usable], grown_lo, grown_hi, hull_res,
                                     min_views=max(2, len(usable) // 2), tolerated_misses=cfg.mask_hull_tolerance)
    if len(hull) == 0:
        log("[rays] automatic masks: their visual hull is empty (the photos' masks disagree); "
            "going on without masks")
        return None, {"source": "none", "reason": "the automatic masks' visual hull is empty",
                      "views": per_view, "seconds": round(time.perf_counter() - t0, 2)}
    out = []
    for i, v in enumerate(views):
        h, w = small[i]["shape"]
        outline = seg.hull_silhouette(hull, voxel, small[i]["K"], small[i]["c2w"], h, w)
        m = first[i]
        agreement = seg.iou(m, outline)
        per_view[i].update(grabcut_fraction=round(float(m.mean()), 4), hull_iou=round(agreement, 4),
                           seeds_object_px=small[i]["seeds"][0], seeds_background_px=small[i]["seeds"][1])
        if "dropped" not in per_view[i] and agreement < cfg.mask_min_hull_iou:
            per_view[i]["dropped"] = (f"its mask overlaps the other photos' visual hull by IoU {agreement:.2f} "
                                      f"(< rays.mask_min_hull_iou {cfg.mask_min_hull_iou})")
        if "dropped" in per_view[i]:
            log(f"[rays] automatic mask of {v['name']} dropped: {per_view[i]['dropped']}; "
                "it takes the other photos' visual hull instead")
            m = outline
        else:
            m = m & cv2.dilate(outline.astype(np.uint8), seg.disk(2)).astype(bool)
        H, W = v["rgb"].shape[:2]
        full = cv2.resize(m.astype(np.uint8) * 255, (W, H), interpolation=cv2.INTER_LINEAR)
        out.append(np.where(full > 127, 255, 0).astype(np.uint8))
        per_view[i]["object_fraction"] = round(float((out[-1] > 0).mean()), 4)
    dropped = sum("dropped" in p for p in per_view)
    secs = round(time.perf_counter() - t0, 2)
    log(f"[rays] automatic masks: {len(views) - dropped} of {len(views)} photos segmented "
        f"(GrabCut seeded by the box and the confirmed depths, cut to their visual hull; {secs:.1f} s)")
    return out, {"source": "auto", **record, "views": per_view, "dropped": dropped, "hull_voxels": int(len(hull)),
                 "max_side": cfg.mask_max_side, "seconds": secs}
