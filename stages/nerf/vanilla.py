"""The seed's vanilla NeRF (Mildenhall et al. 2020), kept as the baseline the benchmark measures
against: positional encoding (10 frequencies for position, 4 for direction), an 8x256 MLP with a skip
connection after the 4th layer, a coarse and a fine network, stratified plus importance sampling."""
from __future__ import annotations

import torch

from . import render


def positional_encoding(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """x -> [x, sin(2^k pi x), cos(2^k pi x)]_{k < num_freqs}."""
    freqs = (2.0 ** torch.arange(num_freqs, device=x.device, dtype=x.dtype)) * torch.pi
    xf = x[..., None, :] * freqs[:, None]
    return torch.cat([x, torch.sin(xf).flatten(-2), torch.cos(xf).flatten(-2)], -1)


class NeRFMLP(torch.nn.Module):
    def __init__(self, pos_freqs=10, dir_freqs=4, width=256, depth=8, skip=4):
        super().__init__()
        self.pos_freqs, self.dir_freqs, self.skip = pos_freqs, dir_freqs, skip
        in_pos = 3 + 6 * pos_freqs
        in_dir = 3 + 6 * dir_freqs
        layers = []
        for i in range(depth):
            d_in = in_pos if i == 0 else width + (in_pos if i == skip else 0)
            layers.append(torch.nn.Linear(d_in, width))
        self.layers = torch.nn.ModuleList(layers)
        self.sigma_head = torch.nn.Linear(width, 1)
        self.feature = torch.nn.Linear(width, width)
        self.rgb_hidden = torch.nn.Linear(width + in_dir, width // 2)
        self.rgb_head = torch.nn.Linear(width // 2, 3)

    def forward(self, x, d):
        ex = positional_encoding(x, self.pos_freqs)
        h = ex
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, ex], -1)
            h = torch.relu(layer(h))
        sigma = torch.relu(self.sigma_head(h))[..., 0]
        f = self.feature(h)
        h = torch.relu(self.rgb_hidden(torch.cat([f, positional_encoding(d, self.dir_freqs)], -1)))
        return sigma, torch.sigmoid(self.rgb_head(h))


class VanillaNeRF(torch.nn.Module):
    kind = "vanilla"

    def __init__(self, aabb: torch.Tensor, num_coarse: int = 64, num_fine: int = 128, width: int = 256):
        super().__init__()
        self.register_buffer("aabb", aabb.clone().float())
        self.num_coarse, self.num_fine, self.width = int(num_coarse), int(num_fine), int(width)
        self.coarse = NeRFMLP(width=width)
        self.fine = NeRFMLP(width=width) if num_fine > 0 else None

    def params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def spec(self) -> dict:
        return {"kind": self.kind, "aabb": self.aabb.tolist(), "num_coarse": self.num_coarse,
                "num_fine": self.num_fine, "width": self.width}

    @classmethod
    def from_spec(cls, spec: dict) -> "VanillaNeRF":
        return cls(torch.tensor(spec["aabb"]), spec["num_coarse"], spec["num_fine"], spec["width"])


def sample_pdf(edges: torch.Tensor, weights: torch.Tensor, n: int, u: torch.Tensor | None = None):
    """Inverse-CDF samples (R,n) from piecewise-constant weights (R,S) over interval edges (R,S+1)."""
    w = weights.detach() + 1e-5
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1).contiguous()
    if u is None:
        u = torch.linspace(0.0, 1.0, n + 2, device=w.device)[1:-1].expand(w.shape[0], n)
    idx = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    e0, e1 = edges.detach().gather(-1, idx - 1), edges.detach().gather(-1, idx)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)
    return e0 + frac * (e1 - e0)


def _shade(mlp, rays_o, rays_d, t_starts, t_ends, background):
    t_mid = 0.5 * (t_starts + t_ends)
    pts = rays_o[:, None] + t_mid[..., None] * rays_d[:, None]
    dirs = rays_d[:, None].expand_as(pts)
    sigma, rgb = mlp(pts.reshape(-1, 3), dirs.reshape(-1, 3))
    sigma = sigma.view(t_mid.shape)
    weights, _, _ = render.render_weights(sigma, t_ends - t_starts)
    return {"rgb": render.composite(weights, rgb.view(*t_mid.shape, 3), background),
            "opacity": render.accumulated_opacity(weights), "weights": weights, "sigma": sigma}


def render_vanilla(model: VanillaNeRF, rays_o, rays_d, near, far, background, generator=None,
                   want_depth: bool = False):
    """Coarse pass on stratified samples, fine pass on coarse + importance samples (both returned)."""
    t0, t1, hit = render.ray_aabb(rays_o, rays_d, model.aabb)
    t0 = torch.maximum(t0, near)
    t1 = torch.maximum(torch.minimum(t1, far), t0)
    R = rays_o.shape[0]
    jitter = None
    if generator is not None:
        jitter = torch.rand(R, model.num_coarse, generator=generator, device=rays_o.device)
    ts, te = render.uniform_intervals(t0, t1, model.num_coarse, jitter)
    coarse = _shade(model.coarse, rays_o, rays_d, ts, te, background)
    out = {"rgb": coarse["rgb"], "opacity": coarse["opacity"], "samples": R * model.num_coarse}
    if model.fine is not None:
        edges = torch.cat([ts, te[:, -1:]], -1)
        u = None
        if generator is not None:
            u = torch.rand(R, model.num_fine, generator=generator, device=rays_o.device).sort(-1).values
        t_new = sample_pdf(edges, coarse["weights"], model.num_fine, u)
        t_all = torch.cat([0.5 * (ts + te), t_new], -1).sort(-1).values
        mids = 0.5 * (t_all[:, 1:] + t_all[:, :-1])
        fs = torch.cat([t0[:, None], mids], -1)
        fe = torch.cat([mids, t1[:, None]], -1)
        fine = _shade(model.fine, rays_o, rays_d, fs, fe, background)
        out = {"rgb": fine["rgb"], "opacity": fine["opacity"], "rgb_coarse": coarse["rgb"],
               "samples": R * (model.num_coarse + model.num_fine)}
        ts, te, sigma, weights = fs, fe, fine["sigma"], fine["weights"]
    else:
        sigma, weights = coarse["sigma"], coarse["weights"]
    if want_depth:
        out["depth_expected"] = render.expected_depth(weights, ts, te)
        out["depth_median"] = render.median_depth(sigma, ts, te, fallback=0.0)
    return out
