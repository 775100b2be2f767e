"""The training data: the rays stage's views as flat per-pixel columns (rays, colours, masks), the
mip levels the field trains at, and the held-out split."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np
import torch

from stages.base import StageError


class TrainingError(RuntimeError):
    pass


@dataclass
class Views:
    """Rays of a set of views on the training device: per-ray columns that are tensors, or (from
    ``load_views``) made on demand from the cameras and the photos' 8-bit pixels."""

    names: list
    origins: torch.Tensor
    directions: torch.Tensor
    rgb: torch.Tensor
    """(N,3) target colour in [0,1], composited on the background where there is a mask."""
    mask: torch.Tensor
    """(N,) 1 on the object, 0 on the background (all 1 without masks)."""
    near_far: torch.Tensor
    """(N,2) per-ray near/far (from its camera)."""
    sizes: list = dc_field(default_factory=list)
    """(H, W) per view, rays of view k contiguous."""
    valid: torch.Tensor | None = None
    """(N,) bool, False on padding pixels (no real photo behind them); None when every pixel is real."""

    def __post_init__(self):
        # int32: 4 bytes a real pixel where int64 would double a bundle's resident size
        self.valid_idx = None if self.valid is None else torch.nonzero(self.valid).squeeze(1).to(torch.int32)

    def __len__(self):
        return self.origins.shape[0]

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` random ray indices, drawn from the valid rays only."""
        n = len(self) if self.valid_idx is None else len(self.valid_idx)
        idx = torch.randint(0, n, (count,), generator=generator).to(self.origins.device)
        return idx if self.valid_idx is None else self.valid_idx[idx].long()


def exposure_gain(rgb: np.ndarray, weight: np.ndarray, target: float, max_gain: float) -> float:
    """The gain that takes the 99th percentile of the brightest channel of the weighted pixels (rgb
    (N,3) uint8, weight (N,) > 0 where a pixel counts) to ``target`` (0-1), within [1, max_gain]."""
    sel = np.asarray(weight) > 0
    if not sel.any():
        return 1.0
    level = float(np.percentile(np.asarray(rgb)[sel].max(1), 99)) / 255.0
    return float(np.clip(target / max(level, 1e-6), 1.0, max_gain))


class Column:
    """A per-ray column of a Views, made on demand for the rays asked for (``column[idx]``,
    ``column[a:b]``, ``column[idx, j]``) instead of held for every pixel: a bundle of many large photos
    stays at the photos' own bytes in memory. ``clone()`` makes the whole column."""

    def __init__(self, count: int, width: int | None, dtype, device):
        self.shape = (count,) if width is None else (count, width)
        self.dtype, self.device = dtype, torch.device(device)

    def __len__(self):
        return self.shape[0]

    def _rows(self, idx) -> torch.Tensor:
        raise NotImplementedError

    def __getitem__(self, key):
        col = None
        if isinstance(key, tuple):
            key, col = key
        if isinstance(key, slice):
            key = torch.arange(*key.indices(self.shape[0]), device=self.device)
        idx = torch.as_tensor(key, device=self.device)
        idx = torch.nonzero(idx).squeeze(1) if idx.dtype == torch.bool else idx.long()
        out = self._rows(idx.reshape(-1)).reshape(*idx.shape, *self.shape[1:])
        return out if col is None else out[..., col]

    def clone(self) -> torch.Tensor:
        return self[:]


class CameraRays(Column):
    """Origins, unit directions or near/far of every pixel's ray, from its view's camera (the rays stage's
    pixel-centre rays, ``vision.geometry.pixels_to_rays``, computed in float64 as it does)."""

    def __init__(self, cams: list, what: str, device):
        sizes = [c["width"] * c["height"] for c in cams]
        super().__init__(sum(sizes), 2 if what == "near_far" else 3, torch.float32, device)
        self.what = what
        self.starts = torch.tensor(np.cumsum([0] + sizes[:-1]), dtype=torch.int64, device=self.device)
        self.width = torch.tensor([c["width"] for c in cams], dtype=torch.int64, device=self.device)
        self.K = torch.tensor(np.array([c["K"] for c in cams], np.float64), device=self.device)
        self.c2w = torch.tensor(np.array([c["c2w"] for c in cams], np.float64), device=self.device)
        self.near_far = torch.tensor(np.array([c["near_far"] for c in cams], np.float32), device=self.device)

    def column(self, what: str) -> "CameraRays":
        """The same cameras' ``what`` column (their tensors shared, not copied)."""
        other = copy.copy(self)
        other.what, other.shape = what, (self.shape[0], 2 if what == "near_far" else 3)
        return other

    def _rows(self, idx):
        return self.through(idx, None)

    def through(self, idx: torch.Tensor, offsets: torch.Tensor | None) -> torch.Tensor:
        """The column's rows for the rays through pixel ``idx`` (N,) moved by ``offsets`` (N,2) pixels
        (x, y) from the pixel centre (None: through the centre)."""
        idx = idx.long()
        view = torch.searchsorted(self.starts, idx, right=True) - 1
        if self.what == "near_far":
            return self.near_far[view]
        c2w = self.c2w[view]
        if self.what == "origins":
            return c2w[:, :3, 3].float()
        pix = idx - self.starts[view]
        width = self.width[view]
        u = (pix % width).double() + 0.5
        v = torch.div(pix, width, rounding_mode="floor").double() + 0.5
        if offsets is not None:
            u = u + offsets[:, 0].double()
            v = v + offsets[:, 1].double()
        K = self.K[view]
        x = (u - K[:, 0, 2] - K[:, 0, 1] * (v - K[:, 1, 2]) / K[:, 1, 1]) / K[:, 0, 0]
        y = (v - K[:, 1, 2]) / K[:, 1, 1]
        d = torch.stack([x, y, torch.ones_like(x)], 1)
        d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], d)
        return (d / torch.linalg.norm(d, dim=1, keepdim=True)).float()


class PixelColours(Column):
    """Target colours (``what`` 'rgb': photo x gain, over the background where there is a mask) or mask
    values (``what`` 'mask') from the photos' own 8-bit pixels."""

    def __init__(self, rgb_u8: torch.Tensor, mask_u8: torch.Tensor, has_masks: bool, background: float,
                 gain: float, what: str):
        super().__init__(len(rgb_u8), 3 if what == "rgb" else None, torch.float32, rgb_u8.device)
        self.rgb_u8, self.mask_u8, self.has_masks = rgb_u8, mask_u8, has_masks
        self.background, self.gain, self.what = background, gain, what

    def _rows(self, idx):
        mask = self.mask_u8[idx].float().div(255.0) if self.has_masks else torch.ones(len(idx), device=self.device)
        if self.what == "mask":
            return mask
        rgb = self.rgb_u8[idx].float().div(255.0)
        if self.gain != 1.0:
            rgb = rgb.mul(self.gain).clamp_(max=1.0)
        return rgb * mask[:, None] + self.background * (1 - mask[:, None])


def downscale_camera(cam: dict, f: int) -> dict:
    """The camera of a view averaged over f x f pixel blocks: W // f x H // f pixels, K scaled so that
    a block's centre, f (u + 0.5) in the full view, is the centre u + 0.5 of coarse pixel u."""
    out = dict(cam)
    out["width"], out["height"] = int(cam["width"]) // f, int(cam["height"]) // f
    K = np.array(cam["K"], dtype=np.float64)
    K[:2] /= f
    out["K"] = K.tolist()
    return out


def downscale_pixels(rgb: np.ndarray, mask: np.ndarray, valid: np.ndarray, f: int, has_masks: bool):
    """A view's 8-bit colours (H,W,3), mask and valid flags (H,W) averaged over f x f blocks (the last
    H % f rows and W % f columns dropped). With masks the colour is mask-weighted, so that the coarse
    pixel composited on a background is the mean of its block's composites; a block is valid only if all
    of its pixels are."""
    H, W = mask.shape
    h, w = H // f, W // f

    def block_sum(a):
        a = np.asarray(a[:h * f, :w * f], dtype=np.float64)
        return a.reshape(h, f, w, f, *a.shape[2:]).sum((1, 3))

    plain = block_sum(rgb) / (f * f)
    weight = block_sum(mask)
    colour = plain
    if has_masks:
        colour = np.where(weight[..., None] > 0, block_sum(rgb * mask[..., None].astype(np.float64))
                          / np.maximum(weight[..., None], 1e-12), plain)
    to_u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    ok = np.asarray(valid[:h * f, :w * f]).reshape(h, f, w, f).min((1, 3))
    return to_u8(colour), to_u8(weight / (f * f)), ok.astype(np.uint8)


def load_views(rays_dir: Path, cams: list, names: list, device, has_masks: bool, background: float = 1.0,
               gain: float = 1.0, downscale: int = 1) -> Views:
    """The views ``names`` of the rays stage's bundle: their photos' 8-bit colours, masks and valid flags
    (5 bytes a pixel), with each ray's origin, direction and near/far made from its camera when a batch
    asks for it (the bundle's float rays are 32 bytes a pixel and are not read). ``downscale`` f > 1:
    each view averaged over f x f pixel blocks (``downscale_pixels``, ``downscale_camera``)."""
    c = np.load(rays_dir / "rgb.npy", mmap_mode="r")
    m = np.load(rays_dir / "mask.npy", mmap_mode="r")
    # bundles from before the valid-pixel flag have none: every pixel counts as real
    v = np.load(rays_dir / "valid.npy", mmap_mode="r") if (rays_dir / "valid.npy").exists() else None
    by_name = {cam["name"]: cam for cam in cams}
    chosen = [by_name[n] for n in names]
    parts = {k: [] for k in ("c", "m", "v")}
    for cam in chosen:
        sl = slice(cam["offset"], cam["offset"] + cam["width"] * cam["height"])
        rgb, mask = np.asarray(c[sl]), np.asarray(m[sl])
        valid = np.asarray(v[sl]) if v is not None else np.full(sl.stop - sl.start, 255, np.uint8)
        if downscale > 1:
            hw = (cam["height"], cam["width"])
            rgb, mask, valid = downscale_pixels(rgb.reshape(*hw, 3), mask.reshape(hw), valid.reshape(hw),
                                                downscale, has_masks)
            rgb, mask, valid = rgb.reshape(-1, 3), mask.reshape(-1), valid.reshape(-1)
        parts["c"].append(rgb)
        parts["m"].append(mask)
        parts["v"].append(valid)
    if downscale > 1:
        chosen = [downscale_camera(cam, downscale) for cam in chosen]
    cat = {k: torch.from_numpy(np.concatenate(x) if x else np.zeros((0,), np.uint8)) for k, x in parts.items()}
    rgb_u8, mask_u8 = cat["c"].reshape(-1, 3).to(device), cat["m"].to(device)
    valid = cat["v"] > 0
    everywhere = bool(valid.all())
    origins = CameraRays(chosen, "origins", device)
    return Views(list(names), origins, origins.column("directions"),
                 PixelColours(rgb_u8, mask_u8, has_masks, background, gain, "rgb"),
                 PixelColours(rgb_u8, mask_u8, has_masks, background, gain, "mask"),
                 origins.column("near_far"), [(cam["height"], cam["width"]) for cam in chosen],
                 None if everywhere else valid.to(device))


PRIOR_SOURCES = {"photo-consistent": 0, "sfm": 1}
"""The rays stage's depth_prior.npz ``source`` codes."""


def training_depth_prior(path, cams_train: list, downscale: int = 1, sources: str = "all"):
    """The rays stage's depth prior restricted to the training views, as (indices into the training
    Views' rays, distances, weights of 1): a held-out view's depths never reach training. With
    ``downscale`` f the training views are f x f blocks: a prior pixel goes to the block that holds it.
    ``sources``: 'all', or only the 'sfm' or the 'photo-consistent' points."""
    if not path.exists():
        return None
    with np.load(path) as f:
        g, t = f["ray_index"], f["t"]
        if sources != "all":
            keep = f["source"] == PRIOR_SOURCES[sources]
            g, t = g[keep], t[keep]
    local, dist, start = [], [], 0
    for c in cams_train:
        n = c["width"] * c["height"]
        m = (g >= c["offset"]) & (g < c["offset"] + n)
        pix = g[m] - c["offset"]
        w, h = c["width"] // downscale, c["height"] // downscale
        x, y = pix % c["width"] // downscale, pix // c["width"] // downscale
        inside = (x < w) & (y < h)
        local.append(y[inside] * w + x[inside] + start)
        dist.append(t[m][inside])
        start += w * h
    idx, dist = np.concatenate(local), np.concatenate(dist).astype(np.float32)
    return torch.from_numpy(idx), torch.from_numpy(dist), torch.ones(len(idx))


def mvs_depth_prior(mvs_dir, cams_train: list, downscale: int = 1):
    """The mvs stage's confirmed depths of the training views as supervised rays: each depth pixel's
    point, carried to the training view's pixel that holds it (the mvs stage works at its own size, the
    field at the photos' size / ``downscale``), as (indices into the training Views' rays, distances
    along the rays, weights: the sweep's score in [0.5, 1], so that a depth the photos barely agree on
    pulls less, as Dense Depth Priors weights by uncertainty)."""
    mvs_dir = Path(mvs_dir)
    if not (mvs_dir / "views.json").exists():
        return None
    import json

    listing = json.loads((mvs_dir / "views.json").read_text())
    if not listing.get("swept", True):
        return None
    rows = {r["name"]: r for r in listing["views"]}
    local, dist, weight, start = [], [], [], 0
    for c in cams_train:
        w, h = c["width"] // downscale, c["height"] // downscale
        row = rows.get(c["name"])
        if row is not None:
            with np.load(mvs_dir / f"{c['name']}.npz") as f:
                z, conf = f["z_depth"], f["confidence"]
            v, u = np.nonzero(z > 0)
            zz = z[v, u].astype(np.float64)
            K = np.asarray(row["K"], np.float64)
            # the camera-frame point of each pixel centre, and its distance from the camera
            x = ((u + 0.5) - K[0, 2]) / K[0, 0] * zz
            y = ((v + 0.5) - K[1, 2]) / K[1, 1] * zz
            t = np.sqrt(x * x + y * y + zz * zz)
            cu = np.floor((u + 0.5) * w / row["width"]).astype(np.int64)
            cv = np.floor((v + 0.5) * h / row["height"]).astype(np.int64)
            inside = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
            local.append(cv[inside] * w + cu[inside] + start)
            dist.append(t[inside].astype(np.float32))
            weight.append(conf[v, u][inside].astype(np.float32))
        start += w * h
    if not local:
        return None
    return (torch.from_numpy(np.concatenate(local)), torch.from_numpy(np.concatenate(dist)),
            torch.from_numpy(np.concatenate(weight)))


def depth_prior(rays_dir, mvs_dir, cams_train: list, downscale: int, sources: str):
    """nerf.depth_prior_sources' rays: the rays stage's points ('all', 'sfm', 'photo-consistent'), the mvs
    stage's depths ('mvs'), or the mvs depths and the SfM points ('mvs+sfm'), as (indices, distances,
    weights)."""
    parts = []
    if sources in ("mvs", "mvs+sfm"):
        parts.append(mvs_depth_prior(mvs_dir, cams_train, downscale))
    if sources != "mvs":
        parts.append(training_depth_prior(Path(rays_dir) / "depth_prior.npz", cams_train, downscale,
                                          "sfm" if sources == "mvs+sfm" else sources))
    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    return tuple(torch.cat([p[k] for p in parts]) for k in range(3))


def training_exposure_gain(rays_dir, cams: list, names: list, has_masks: bool, cfg) -> float:
    """nerf.exposure_normalise's gain, from the training views' object pixels (real pixels, and inside
    the masks where there are masks)."""
    if not cfg.exposure_normalise or not names:
        return 1.0
    rgb = np.load(rays_dir / "rgb.npy", mmap_mode="r")
    mask = np.load(rays_dir / "mask.npy", mmap_mode="r")
    valid = np.load(rays_dir / "valid.npy", mmap_mode="r") if (rays_dir / "valid.npy").exists() else None
    by_name = {c["name"]: c for c in cams}
    cols, weights = [], []
    for n in names:
        c = by_name[n]
        sl = slice(c["offset"], c["offset"] + c["width"] * c["height"])
        w = np.asarray(mask[sl]) > 127 if has_masks else np.ones(sl.stop - sl.start, bool)
        if valid is not None:
            w &= np.asarray(valid[sl]) > 0
        cols.append(np.asarray(rgb[sl])[::4])  # every 4th pixel: a percentile needs no more
        weights.append(w[::4])
    return exposure_gain(np.concatenate(cols), np.concatenate(weights), cfg.exposure_target, cfg.exposure_max_gain)
