"""The per-view work: each view's depth rendered from the field and refined by the photos (or the mvs
stage's, as it is), checked and packed for the fuse stage."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from stages.base import StageError
from vision.depth_maps import merge_by_score, ray_distance_to_z, valid_depth

from .refine import refine_view


class DepthViews:
    """What one view's depth needs, loaded once per process (the stage's own, or each Ray worker's):
    the field, the photos at the mvs stage's working size and their texture thresholds.
    ``compute(index)`` is the per-view work (render and photometric refinement, or the mvs stage's
    depth as it is); it reads, and writes nothing."""

    def __init__(self, rays_dir: Path, mvs_dir: Path, nerf_dir: Path, cfg, device: str, trained: bool):
        import torch

        from stages.nerf.model import load_model
        from stages.rays.bundle import WorkingPhotos
        from stages.rays.split import read_split

        self.cfg, self.rays_dir, self.mvs_dir = cfg, Path(rays_dir), Path(mvs_dir)
        mvs = json.loads((self.mvs_dir / "views.json").read_text())
        self.mvs_swept = bool(mvs.get("swept", True))
        if cfg.source == "sweep" and not self.mvs_swept:
            raise StageError("depth.source is 'sweep' (no field was trained, or it was asked) but the mvs stage swept "
                             "no depth (mvs.sweep auto skips the sweep on a capture with masks): set mvs.sweep=always")
        self.mvs_rows = {r["name"]: r for r in mvs["views"]}
        train, held = read_split(self.rays_dir)
        self.held = set(held)
        self.device = torch.device(device)
        self.model = spec = self.background = None
        self.exposure_gain = 1.0
        if cfg.source == "nerf":
            if not trained:
                raise StageError("nerf.model is 'none' (no radiance field was trained): set depth.source=sweep, "
                                 "or train one (nerf.model=grid)")
            self.model, spec = load_model(Path(nerf_dir), self.device)
            self.background = torch.tensor(spec["background"], dtype=torch.float32, device=self.device)
            self.exposure_gain = float(spec.get("exposure_gain", 1.0))  # the field's colours / the photos
        # the sweep trains nothing, so nothing is held out from its mesh: every view takes part
        self.has_masks = bool(json.loads((self.rays_dir / "scene.json").read_text()).get("has_masks"))
        with_held = cfg.include_holdout == "always" or (cfg.include_holdout == "auto" and not self.has_masks)
        self.names = train + (held if with_held or cfg.source == "sweep" else [])
        # the mvs stage's size, so that a field's depth and the photos' own align pixel for pixel
        self.photos = WorkingPhotos(self.rays_dir, self.names, 0, scale=float(mvs["working_scale"]),
                                    pixels=self.model is not None)
        self.scale, self.work, self.by_name = self.photos.scale, self.photos.work, self.photos.by_name
        self.aabb, self.centre = self.photos.aabb, self.photos.centre
        self.o_all = np.load(self.rays_dir / "rays_o.npy", mmap_mode="r")
        self.d_all = np.load(self.rays_dir / "rays_d.npy", mmap_mode="r")
        self.grays_t = [torch.from_numpy(g) for g in self.photos.grays]
        self.min_std = [self.mvs_rows[n]["texture_min_std"] for n in self.names]
        self.drop_unjudged = cfg.unjudged_depths == "drop" or (cfg.unjudged_depths == "auto" and not self.has_masks)

    def compute(self, index: int) -> tuple[dict, np.ndarray, dict, dict]:
        """View ``index``: (its views.json row, z_depth, the arrays of its .npz, seconds and counts)."""
        import torch

        from stages.nerf.model import render_view_outputs
        from vision.geometry import pixel_centers, pixels_to_rays

        cfg, model, device = self.cfg, self.model, self.device
        name = self.names[index]
        c, wc = self.by_name[name], self.work[index]
        H, W = wc["height"], wc["width"]
        rgb_photo, _, real, mask = self.photos.photos[index] if model is not None else (None,) * 4
        far_z = c["near_far"][1]
        row, arrays, tally = {}, {}, {"refine_s": 0.0, "refined": 0, "rejected": 0, "refinable": 0}
        if model is not None:
            if self.scale >= 1.0:
                sl = slice(c["offset"], c["offset"] + H * W)
                o = torch.from_numpy(np.array(self.o_all[sl], np.float32))
                d = torch.from_numpy(np.array(self.d_all[sl], np.float32))
            else:
                o_np, d_np = pixels_to_rays(pixel_centers(H, W), np.asarray(wc["K"]), np.asarray(c["c2w"]))
                o, d = torch.from_numpy(o_np.astype(np.float32)), torch.from_numpy(d_np.astype(np.float32))
            o, d = o.to(device), d.to(device)
            nf = torch.tensor(c["near_far"], dtype=torch.float32, device=device).expand(H * W, 2)
            out = render_view_outputs(model, o, d, nf, self.background, cfg.chunk_rays, cfg.normals)
            t = out["depth_median" if cfg.fused_depth == "median" else "depth_expected"]
            t = np.where(t > 0, t, np.nan)  # 0 is "no crossing" from the renderer
            z = ray_distance_to_z(t, np.asarray(d.cpu()), np.asarray(c["c2w"])).reshape(H, W)
            conf = out["opacity"].reshape(H, W)
            ok, dropped = valid_depth(z, conf, cfg.min_opacity, far_z, mask, real)
            z_rendered = np.where(ok, z, 0.0).astype(np.float32)
            arrays.update(z_depth_rendered=z_rendered, ray_depth_median=out["depth_median"].reshape(H, W).astype(np.float32),
                          ray_depth_expected=out["depth_expected"].reshape(H, W).astype(np.float32),
                          rgb=(np.clip(out["rgb"].reshape(H, W, 3) / self.exposure_gain, 0, 1) * 255 + 0.5
                               ).astype(np.uint8))
            if "normals" in out:
                arrays["normals"] = out["normals"].reshape(H, W, 3).astype(np.float16)
            if cfg.photometric_refine:
                t0 = time.perf_counter()
                z_ref, score, row = refine_view(cfg, z_rendered, ok, index, self.grays_t, self.work, self.centre,
                                                self.min_std[index])
                tally["refine_s"] = time.perf_counter() - t0
                tally["refinable"] = int(ok.sum())
                tally["refined"] = int(round(row["refined_fraction"] * ok.sum()))
                kept = ok & (z_ref > 0)
                dropped["photometric_reject"] = int((ok & ~kept).sum())
                tally["rejected"] = dropped["photometric_reject"]
                beyond = kept & (z_ref > far_z)  # the sweep may step past the far bound
                dropped["beyond_far"] += int(beyond.sum())
                ok = kept & ~beyond
                if self.drop_unjudged:
                    unjudged = ok & (score <= -1.0 + 1e-6)
                    dropped["unjudged_by_the_photos"] = int(unjudged.sum())
                    ok = ok & ~unjudged
                z = z_ref
                arrays["photometric_score"] = score
            merge = cfg.merge_mvs if cfg.merge_mvs != "auto" else ("off" if self.has_masks else "fill")
            if not self.mvs_swept:
                merge = "off"  # nothing to merge: the depth stage's report says so
            if merge != "off":
                # 'fill': the mvs stage's confirmed depth wherever it has one, the field's in its holes;
                # 'score': the one with the higher NCC (the refinement's best-of-a-range NCC runs higher
                # than the sweep's aggregated one, so this leans to the field)
                with np.load(self.mvs_dir / f"{name}.npz") as f:
                    z_mvs, s_mvs = f["z_depth"], f["photometric_score"]
                arrays["z_depth_field"] = np.where(ok, z, 0.0).astype(np.float32)  # what the field alone gave
                s_field = arrays.get("photometric_score", np.full(z.shape, -1.0, np.float32))
                if merge == "fill" and cfg.fill_radius_px >= 0 and not self.has_masks:
                    import cv2

                    # holes inside what the photos confirmed, not the field's extension beyond it (where,
                    # without masks, it is mostly background); radius 0: no hole at all
                    r = int(cfg.fill_radius_px)
                    inner = z_mvs > 0
                    if r > 0:
                        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                        inner = cv2.morphologyEx(inner.astype(np.uint8), cv2.MORPH_CLOSE, disk) > 0
                    dropped["outside_the_mvs_holes"] = int((ok & ~inner).sum())
                    ok = ok & inner
                z, ok, take = merge_by_score(z, ok, s_field, z_mvs, s_mvs if merge == "score" else None)
                row["from_mvs_fraction"] = round(float(take.sum()) / max(int(ok.sum()), 1), 4)
        else:
            # the mvs stage's depth, already confirmed across views
            with np.load(self.mvs_dir / f"{name}.npz") as f:
                z, score, conf, rgb_photo = f["z_depth"], f["photometric_score"], f["confidence"], f["rgb"]
            m = self.mvs_rows[name]
            row = {k: v for k, v in m.items() if k not in ("name", "width", "height", "K", "dropped", "valid_fraction",
                                                           "split", "texture_min_std", "source_views")}
            dropped = dict(m["dropped"])
            ok = z > 0
            arrays.update(photometric_score=score, rgb=rgb_photo)
        arrays["confidence"] = np.asarray(conf, np.float32)
        z_out = np.where(ok, z, 0.0).astype(np.float32)
        return {"name": name, "width": W, "height": H, "K": wc["K"], "dropped": dropped, **row}, z_out, arrays, tally
