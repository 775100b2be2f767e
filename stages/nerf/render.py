"""Volume-rendering math: small pure functions on tensors, no I/O, no module state.

Shapes: R rays, S samples per ray, C channels. Samples are intervals [t_start, t_end) along each
ray with a constant density inside, which makes the quadrature exact for piecewise-constant fields:

    delta_i = t_end_i - t_start_i
    alpha_i = 1 - exp(-sigma_i delta_i)
    T_i     = exp(-sum_{j<i} sigma_j delta_j)      (exclusive cumulative sum in log space)
    w_i     = T_i alpha_i

Transmittance comes from the exclusive cumsum, not a cumprod of (1 - alpha): the cumprod's gradient
is wrong when a factor is 0 and underflows for long opaque runs.
"""
from __future__ import annotations

import math

import torch

T_TERMINATE = 1e-4
"""Early ray termination: samples behind a transmittance below this are not evaluated."""


def ray_aabb(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor):
    """Entry and exit distances of rays through an axis-aligned box.

    origins, directions: (R,3); aabb: (2,3) [min, max]. Direction components may be exactly 0.
    Returns t_near (R,), t_far (R,), hit (R,) bool. t_near is clamped at 0, so a camera inside the
    box starts at its own centre; rays that miss have hit False and t_near = t_far = 0.
    """
    lo, hi = aabb[0], aabb[1]
    zero = directions == 0
    safe_d = torch.where(zero, torch.ones_like(directions), directions)
    t1 = (lo - origins) / safe_d
    t2 = (hi - origins) / safe_d
    inside_slab = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t1, math.inf)
    # a ray parallel to a slab is inside it for all t, or never
    t_lo = torch.where(zero, torch.where(inside_slab, -inf, inf), torch.minimum(t1, t2))
    t_hi = torch.where(zero, torch.where(inside_slab, inf, -inf), torch.maximum(t1, t2))
    t_near = t_lo.amax(-1).clamp_min(0.0)
    t_far = t_hi.amin(-1)
    hit = t_far > t_near
    zeros = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zeros), torch.where(hit, t_far, zeros), hit


def uniform_intervals(t_near: torch.Tensor, t_far: torch.Tensor, num_samples: int,
                      jitter: torch.Tensor | None = None):
    """Split [t_near, t_far] of each ray into ``num_samples`` equal intervals.

    jitter: optional (R, S) in [0,1) to shift the interval edges (stratified sampling).
    Returns t_starts, t_ends: (R, S).
    """
    u = torch.linspace(0.0, 1.0, num_samples + 1, dtype=t_near.dtype, device=t_near.device)
    edges = t_near[:, None] + (t_far - t_near)[:, None] * u[None]
    if jitter is not None:
        step = ((t_far - t_near) / num_samples)[:, None]
        shift = (jitter - 0.5) * step
        inner = edges[:, 1:-1] + 0.5 * (shift[:, 1:] + shift[:, :-1])
        edges = torch.cat([edges[:, :1], inner, edges[:, -1:]], dim=1)
    return edges[:, :-1], edges[:, 1:]


def optical_depth(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """sigma_i delta_i, with negative densities and deltas treated as 0 and infinities kept finite."""
    return (sigma.clamp_min(0.0) * deltas.clamp_min(0.0)).nan_to_num(0.0, posinf=1e10)


def render_weights(sigma: torch.Tensor, deltas: torch.Tensor):
    """(R,S) densities and interval lengths -> weights w, transmittance T, alpha (all (R,S))."""
    tau = optical_depth(sigma, deltas)
    alpha = -torch.expm1(-tau)
    exclusive = torch.cumsum(tau, dim=-1) - tau
    transmittance = torch.exp(-exclusive)
    return transmittance * alpha, transmittance, alpha


def accumulated_opacity(weights: torch.Tensor) -> torch.Tensor:
    """(R,S) -> (R,): sum of weights = 1 - transmittance after the last sample."""
    return weights.sum(-1)


def composite(weights: torch.Tensor, values: torch.Tensor, background: torch.Tensor | float | None = None):
    """Volume-render any per-sample vector: (R,S), (R,S,C) -> (R,C), plus (1 - opacity) * background."""
    out = (weights[..., None] * values).sum(-2)
    if background is not None:
        out = out + (1.0 - accumulated_opacity(weights))[..., None] * background
    return out


def expected_depth(weights: torch.Tensor, t_starts: torch.Tensor, t_ends: torch.Tensor,
                   fallback: torch.Tensor | float = 0.0, eps: float = 1e-10):
    """sum w_i t_i / sum w_i at interval midpoints; ``fallback`` where the ray gathered no weight."""
    t_mid = 0.5 * (t_starts + t_ends)
    acc = accumulated_opacity(weights)
    depth = (weights * t_mid).sum(-1) / acc.clamp_min(eps)
    fallback = torch.as_tensor(fallback, dtype=depth.dtype, device=depth.device)
    return torch.where(acc > eps, depth, fallback.expand_as(depth))


def median_depth(sigma: torch.Tensor, t_starts: torch.Tensor, t_ends: torch.Tensor,
                 fallback: torch.Tensor | float = math.inf, level: float = 0.5):
    """Distance where the accumulated weight crosses ``level`` (exact for piecewise-constant density).

    Inside the crossing interval i the accumulated weight is 1 - T_i exp(-sigma_i s), so the crossing
    is at s = log(T_i / (1 - level)) / sigma_i. Rays that never reach ``level`` get ``fallback``.
    """
    deltas = t_ends - t_starts
    weights, transmittance, _ = render_weights(sigma, deltas)
    cum = torch.cumsum(weights, dim=-1)
    crossed = cum >= level
    any_cross = crossed.any(-1)
    idx = torch.argmax(crossed.to(torch.int8), dim=-1, keepdim=True)
    T_i = transmittance.gather(-1, idx).squeeze(-1)
    tau_i = optical_depth(sigma, deltas).gather(-1, idx).squeeze(-1)
    d_i = deltas.gather(-1, idx).squeeze(-1)
    frac = torch.log((T_i / (1.0 - level)).clamp_min(1.0)) / tau_i.clamp_min(1e-12)
    t = t_starts.gather(-1, idx).squeeze(-1) + d_i * frac.clamp(0.0, 1.0)
    fallback = torch.as_tensor(fallback, dtype=t.dtype, device=t.device)
    return torch.where(any_cross, t, fallback.expand_as(t))


def distortion_loss(weights: torch.Tensor, t_mid: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """(R,) Mip-NeRF 360's distortion loss for intervals ordered along each ray:

        sum_ij w_i w_j |m_i - m_j|  +  1/3 sum_i w_i^2 delta_i

    (m the interval midpoints). Small when the weight sits in one short run, as on an opaque surface,
    and large for weight spread along the ray (fog, floaters, a surface smeared over many cells). The
    double sum is 2 sum_i w_i (m_i W_<i - S_<i) with W, S exclusive cumsums of w and w m, so it costs O(S).
    Padded entries must have zero weight; their midpoints may be anything.
    """
    wm = weights * t_mid
    w_before = torch.cumsum(weights, -1) - weights
    wm_before = torch.cumsum(wm, -1) - wm
    between = 2.0 * (weights * (t_mid * w_before - wm_before)).sum(-1)
    within = (weights ** 2 * deltas.clamp_min(0.0)).sum(-1) / 3.0
    return between + within


def density_normals(density_fn, points: torch.Tensor) -> torch.Tensor:
    """Outward unit normals -grad(sigma)/|grad(sigma)| at (N,3) points (autograd)."""
    with torch.enable_grad():
        x = points.detach().requires_grad_(True)
        sigma = density_fn(x)
        (grad,) = torch.autograd.grad(sigma.sum(), x, create_graph=False)
    n = -grad
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def live_samples(transmittance: torch.Tensor, threshold: float = T_TERMINATE) -> torch.Tensor:
    """(R,S) bool: samples still worth evaluating (early ray termination)."""
    return transmittance > threshold


def sdf_density(sdf: torch.Tensor, beta: torch.Tensor | float) -> torch.Tensor:
    """Density from a signed distance (VolSDF): sigma = (1/beta) Psi_beta(-sdf), Psi_beta the CDF of a
    zero-mean Laplace distribution of scale beta; positive sdf outside the surface. Along a ray crossing
    a plane head on, the optical depth reaches exactly 1/2 at the surface (1 - e^-1/2 = 39 % opacity) and
    grows by 1/beta per unit of depth behind it. Written branch by branch so that neither branch's exp
    overflows (a far-away sample has sdf >> beta)."""
    beta = torch.as_tensor(beta, dtype=sdf.dtype, device=sdf.device)
    inside = 1.0 - 0.5 * torch.exp(sdf.clamp(max=0.0) / beta)
    outside = 0.5 * torch.exp(-sdf.clamp(min=0.0) / beta)
    return torch.where(sdf <= 0, inside, outside) / beta


def sdf_optical_depth_through_plane(u: torch.Tensor, beta: float) -> torch.Tensor:
    """Closed form of the optical depth along a ray meeting a plane head on, u the distance travelled
    past the surface (negative before it): integral of sdf_density(-u') du' from -inf to u."""
    return torch.where(u <= 0, 0.5 * torch.exp(u / beta), u / beta + 0.5 * torch.exp(-u / beta))


def grid_gradient(values: torch.Tensor, voxel_size: float | tuple) -> torch.Tensor:
    """(X,Y,Z) samples on a lattice -> (X-2,Y-2,Z-2,3) central-difference gradient at the inner vertices."""
    h = torch.as_tensor(voxel_size, dtype=values.dtype, device=values.device).expand(3)
    gx = (values[2:, 1:-1, 1:-1] - values[:-2, 1:-1, 1:-1]) / (2 * h[0])
    gy = (values[1:-1, 2:, 1:-1] - values[1:-1, :-2, 1:-1]) / (2 * h[1])
    gz = (values[1:-1, 1:-1, 2:] - values[1:-1, 1:-1, :-2]) / (2 * h[2])
    return torch.stack([gx, gy, gz], -1)


def eikonal_loss(gradient: torch.Tensor) -> torch.Tensor:
    """Mean of (|grad sdf| - 1)^2 over (..., 3) gradients: zero on a true distance field."""
    return ((gradient.norm(dim=-1) - 1.0) ** 2).mean()
