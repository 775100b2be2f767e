"""Held-out evaluation: views rendered, mapped to the photos' exposure, scored (PSNR, SSIM) and
saved beside the photos."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from vision.image_metrics import psnr, ssim

from .data import Views
from .model import probe_stride, render_pixels, view_pixels


def to_photo_exposure(rgb, opacity, background, gain: float, has_masks: bool):
    """A render of a field trained at ``gain`` x the photos' exposure, taken back to the photos': with
    masks only the field's own light is scaled (the white behind the object was never brightened),
    without them the whole picture."""
    if gain == 1.0:
        return rgb
    if not has_masks:
        return rgb / gain
    behind = (1 - opacity)[..., None] * torch.as_tensor(background, dtype=rgb.dtype, device=rgb.device)
    return (rgb - behind) / gain + behind


def evaluate_views(model, views: Views, background, out_dir: Path | None = None, chunk: int = 8192,
                   gain: float = 1.0, has_masks: bool = True, max_pixels: int = 0, per_pixel: int = 1):
    """Full-image PSNR and SSIM on ``views`` (photos at their own exposure: a field trained at ``gain``
    is rendered back to it); writes rendered | real side by side when out_dir is set. With
    ``max_pixels``, a larger view is scored on every s-th row and column (``stride`` s in its row): for
    figures that only show a trend, such as the training views' PSNR beside the held-out one. Each
    pixel is the mean of ``per_pixel`` rays (``nerf.pixel_samples``: rendered as it was trained)."""
    import cv2

    was = model.training
    model.eval()
    rows, start = [], 0
    for name, (H, W) in zip(views.names, views.sizes):
        stride = probe_stride(H, W, max_pixels)
        idx, h, w = view_pixels(start, H, W, stride)
        r = render_pixels(model, views, idx, background, chunk, h, w, per_pixel=per_pixel)
        real = views.rgb[idx].cpu().reshape(h, w, 3)
        pred = to_photo_exposure(r["rgb"], r["opacity"], background, gain, has_masks).clamp(0, 1)
        row = {"name": name}
        if stride > 1:
            row["stride"] = stride
        if views.valid is not None:
            # padding pixels have no real colour: out of PSNR, and shown as the real image to SSIM
            ok = views.valid[idx.to(views.valid.device)].cpu().reshape(h, w)
            row["valid_fraction"] = round(float(ok.float().mean()), 6)
            scored = torch.where(ok[..., None], pred, real)
            row["psnr_db"] = psnr(pred[ok], real[ok]) if bool(ok.any()) else math.nan
            row["ssim"] = ssim(scored, real)
        else:
            row["psnr_db"], row["ssim"] = psnr(pred, real), ssim(pred, real)
        start += H * W
        rows.append(row)
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            pair = torch.cat([pred, real], 1).numpy()
            cv2.imwrite(str(out_dir / (Path(name).stem + ".png")), (pair[..., ::-1] * 255 + 0.5).astype(np.uint8))
    model.train(was)
    return rows
