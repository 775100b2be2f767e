"""The per-view work: each view's depth rendered from the field (or swept), refined, checked and
packed for the fuse stage; the helpers that map ray distance to camera z and depth to pictures."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from stages.base import StageError
from vision.geometry import pixel_footprint

from .refine import refine_view
from .sweep import sweep_view


def ray_distance_to_z(t: np.ndarray, directions: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Camera-z depth of points at distance ``t`` along rays ``directions`` (N,3) from a camera ``c2w``."""
    axis = np.asarray(c2w, np.float64)[:3, 2]
    return np.asarray(t, np.float64) * (np.asarray(directions, np.float64) @ axis)


def valid_depth(z: np.ndarray, confidence: np.ndarray, min_opacity: float, far_z: float,
                mask: np.ndarray | None = None, real: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Pixels whose depth may be fused, and how many were dropped for which reason. ``mask``: on the
    object; ``real``: a real photo pixel, not undistortion padding."""
    finite = np.isfinite(z)
    zf = np.where(finite, z, 0.0)
    reasons = {
        "not_finite": ~finite,
        "not_positive": finite & (zf <= 0),
        "beyond_far": finite & (zf > far_z),
        "low_opacity": ~(confidence >= min_opacity),
    }
    if mask is not None:
        reasons["outside_mask"] = ~mask
    if real is not None:
        reasons["padding_pixel"] = ~real
    bad = np.zeros(z.shape, bool)
    for r in reasons.values():
        bad |= r
    return ~bad, {k: int(v.sum()) for k, v in reasons.items()}


def colourise(values: np.ndarray, valid: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    import cv2

    v = values[valid]
    lo = float(v.min()) if lo is None and v.size else (lo or 0.0)
    hi = float(v.max()) if hi is None and v.size else (hi or 1.0)
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def gray_image(rgb_u8: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 -> (H,W) float32 luminance in 0..1 (Rec. 601 weights)."""
    return (np.asarray(rgb_u8, np.float32) / 255.0) @ np.array([0.299, 0.587, 0.114], np.float32)


def working_scale(cam: dict, aabb: np.ndarray, max_pixels_across: int) -> float:
    """Factor (<= 1) for a view's depth map: no finer than the box's longest side / ``max_pixels_across``
    at the box centre (fusion cannot use more, and every pixel costs rendering and matching time)."""
    if max_pixels_across <= 0:
        return 1.0
    K, c2w = np.asarray(cam["K"], np.float64), np.asarray(cam["c2w"], np.float64)
    footprint = pixel_footprint(np.linalg.norm(c2w[:3, 3] - aabb.mean(0)), K)
    needed = float(np.max(aabb[1] - aabb[0])) / max_pixels_across
    return min(1.0, footprint / needed) if needed > 0 else 1.0


def scaled_camera(cam: dict, scale: float) -> dict:
    """The camera of a view resampled by ``scale``: size rounded, K scaled per axis (exact in the +0.5 frame)."""
    if scale >= 1.0:
        return dict(cam)
    W, H = max(8, round(cam["width"] * scale)), max(8, round(cam["height"] * scale))
    K = np.diag([W / cam["width"], H / cam["height"], 1.0]) @ np.asarray(cam["K"], np.float64)
    return dict(cam, width=W, height=H, K=K.tolist())


def resize(img: np.ndarray, size: tuple[int, int], all_of_block: bool = False) -> np.ndarray:
    """Area-average resize to (W, H); with ``all_of_block`` a boolean map stays True only where its whole
    block was (a padding pixel anywhere under a depth pixel makes it padding)."""
    import cv2

    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    if img.dtype == bool:
        out = cv2.resize(img.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return out >= (1.0 - 1e-6 if all_of_block else 0.5)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


class DepthViews:
    """What one view's depth needs, loaded once per process (the stage's own, or each Ray worker's):
    the field, the photos at the working size and their noise levels. ``compute(index)`` is the
    per-view work (render, photometric refinement or plane sweep); it reads, and writes nothing."""

    def __init__(self, rays_dir: Path, nerf_dir: Path, cfg, device: str, trained: bool):
        import cv2
        import torch

        from vision import stereo
        from stages.nerf.model import load_model

        self.cfg, self.rays_dir = cfg, Path(rays_dir)
        cams = json.loads((self.rays_dir / "cameras.json").read_text())
        scene = json.loads((self.rays_dir / "scene.json").read_text())
        self.aabb = np.asarray(scene["aabb_norm"], np.float64)
        self.centre = self.aabb.mean(0)
        split = json.loads((Path(nerf_dir) / "split.json").read_text())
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
        # the sweep trains nothing, so nothing is held out from it: every view takes part
        self.names = split["train"] + (split["holdout"] if cfg.include_holdout or cfg.source == "sweep" else [])
        self.o_all = np.load(self.rays_dir / "rays_o.npy", mmap_mode="r")
        self.d_all = np.load(self.rays_dir / "rays_d.npy", mmap_mode="r")
        rgb_all = np.load(self.rays_dir / "rgb.npy", mmap_mode="r")
        valid_path = self.rays_dir / "valid.npy"
        real_all = np.load(valid_path, mmap_mode="r") if valid_path.exists() else None
        self.by_name = {c["name"]: c for c in cams}
        self.scale = min(working_scale(self.by_name[n], self.aabb, cfg.max_pixels_across_box) for n in self.names)
        self.work = [scaled_camera(self.by_name[n], self.scale) for n in self.names]

        def photo(i):
            """(rgb uint8, grey float32, real bool or None, mask bool or None) of view i at the working size."""
            c, wc = self.by_name[self.names[i]], self.work[i]
            size = (wc["width"], wc["height"])
            px = np.asarray(rgb_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"], 3)
            rgb = resize(px, size)
            real = None
            if real_all is not None:
                r = np.asarray(real_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"]) > 0
                real = None if r.all() else resize(r, size, all_of_block=True)
            mask = None
            if c.get("has_mask"):
                m = cv2.imread(str(self.rays_dir / "masks" / (self.names[i] + ".png")), cv2.IMREAD_GRAYSCALE)
                mask = None if m is None else resize(m, size) > 127
            return rgb, gray_image(rgb), real, mask

        self.photos = [photo(i) for i in range(len(self.names))]
        self.grays = [p[1] for p in self.photos]
        self.grays_t = [torch.from_numpy(g) for g in self.grays]
        self.min_std = [stereo.textured_threshold(g, cfg.texture_noise_factor) for g in self.grays]

    def compute(self, index: int) -> tuple[dict, np.ndarray, dict, dict]:
        """View ``index``: (its views.json row, z_depth, the arrays of its .npz, seconds and counts)."""
        import torch

        from stages.nerf.model import render_view_outputs
        from vision.geometry import pixel_centers, pixels_to_rays

        cfg, model, device = self.cfg, self.model, self.device
        name = self.names[index]
        c, wc = self.by_name[name], self.work[index]
        H, W = wc["height"], wc["width"]
        rgb_photo, _, real, mask = self.photos[index]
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
                z = z_ref
                arrays["photometric_score"] = score
        else:
            t0 = time.perf_counter()
            z, score, row = sweep_view(cfg, index, self.grays, self.work, self.aabb, self.centre, self.min_std[index])
            tally["refine_s"] = time.perf_counter() - t0
            conf = np.clip(score, 0.0, 1.0).astype(np.float32)
            ok, dropped = valid_depth(z, np.ones_like(z), 0.0, far_z, mask, real)
            dropped["no_photo_agreement"] = dropped.pop("not_positive")
            dropped.pop("low_opacity")
            arrays.update(photometric_score=score, rgb=rgb_photo)
        arrays["confidence"] = np.asarray(conf, np.float32)
        z_out = np.where(ok, z, 0.0).astype(np.float32)
        return {"name": name, "width": W, "height": H, "K": wc["K"], "dropped": dropped, **row}, z_out, arrays, tally
