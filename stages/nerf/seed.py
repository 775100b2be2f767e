"""The field starts where the photos already agree: before the first step, the density grid is made
opaque where the mvs stage's depths put a surface and clear in front of it along each ray (space
carving), so that training refines a surface instead of finding one from fog; cells no depth speaks
of keep the fresh grid's faint density. A signed-distance grid starts as the distance to that surface."""
from __future__ import annotations

import torch

from .field import GridField
from .render import ray_aabb


@torch.no_grad()
def seed_density(field: GridField, rays_o: torch.Tensor, rays_d: torch.Tensor, t_surface: torch.Tensor,
                 surface_log_density: float = 5.0, free_log_density: float = -10.0, margin_voxels: float = 1.5,
                 chunk_rays: int = 8192) -> dict:
    """Set ``field``'s density from (R,3) rays with a known surface at distance ``t_surface`` (R,).

    Each ray votes for the 8 vertices of the cell that holds its surface point (a shell two voxels thick,
    so that rays between two seeded points find no hole), and for the vertex nearest every
    half-voxel step from where it enters the box to ``margin_voxels`` before the surface as free. A vertex
    with at least as many surface votes as free ones becomes opaque (raw + shift = ``surface_log_density``:
    about 0.92 alpha a marching step), one with free votes only becomes clear (``free_log_density``); the
    others keep their value. Returns the vertex counts."""
    n = field.density.shape[0]
    dev = field.density.device
    res = torch.tensor(field.res, device=dev)
    strides = torch.tensor([field.res[1] * field.res[2], field.res[2], 1], device=dev)
    lo, hi = field.aabb[0], field.aabb[1]

    def vertex(x: torch.Tensor) -> torch.Tensor:
        g = torch.round(field.to_grid(x)).long()
        return (torch.minimum(torch.maximum(g, torch.zeros_like(g)), res - 1) * strides).sum(-1)

    corners = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=dev)

    def cell_corners(x: torch.Tensor) -> torch.Tensor:
        base = torch.floor(field.to_grid(x)).long()
        g = base[:, None, :] + corners[None]
        return (torch.minimum(torch.maximum(g, torch.zeros_like(g)), res - 1) * strides).sum(-1).reshape(-1)

    def inside(x: torch.Tensor) -> torch.Tensor:
        return ((x >= lo) & (x <= hi)).all(-1)

    surf = torch.zeros(n, device=dev)
    free = torch.zeros(n, device=dev)
    step = 0.5 * field.voxel_size
    margin = margin_voxels * field.voxel_size
    for s in range(0, len(rays_o), chunk_rays):
        o, d, t = rays_o[s:s + chunk_rays], rays_d[s:s + chunk_rays], t_surface[s:s + chunk_rays]
        # half a voxel behind the surface: the shell's front then meets the ray at the surface, not before it
        p = o + (t[:, None] + 0.5 * field.voxel_size) * d
        ok = inside(p)
        surf.index_add_(0, cell_corners(p[ok]), torch.ones(8 * int(ok.sum()), device=dev))
        t_in, _, hit = ray_aabb(o, d, field.aabb)
        t_in = torch.where(hit, t_in.clamp_min(0.0), t)
        steps = ((t - margin - t_in) / step).clamp_min(0).ceil().long()
        if len(steps) == 0 or int(steps.max()) <= 0:
            continue
        k = torch.arange(int(steps.max()), device=dev)
        keep = k[None, :] < steps[:, None]
        ts = t_in[:, None] + (k[None, :] + 0.5) * step
        x = (o[:, None, :] + ts[..., None] * d[:, None, :])[keep]
        x = x[inside(x)]
        free.index_add_(0, vertex(x), torch.ones(len(x), device=dev))
    opaque = (surf > 0) & (surf >= free)
    clear = (free > 0) & ~opaque
    if field.kind == "sdf":
        import numpy as np
        from scipy.ndimage import distance_transform_edt

        # a thin sheet about the opaque shell: a vertex's distance to it, less half a voxel (on a sphere's
        # depths the median then renders 0.8 voxel in front and 90 % opaque; less a whole voxel, 1.5 in
        # front; none, 0.15 in front and 78 % opaque). Unknown space stays outside: without masks the
        # background's rays carve nothing in the box, and a solid there would wall the cameras in
        shell = opaque.reshape(field.res).cpu().numpy()
        dist = distance_transform_edt(~shell) if shell.any() else np.full(shell.shape, 4.0)
        sdf = torch.from_numpy(dist.reshape(-1).astype(np.float32)).to(dev) - 0.5
        field.density.data[:, 0] = sdf
        return {"opaque_vertices": int(opaque.sum()), "clear_vertices": int(clear.sum()), "vertices": n}
    raw = field.density.data[:, 0]
    raw[opaque] = surface_log_density - field.shift
    raw[clear] = free_log_density - field.shift
    return {"opaque_vertices": int(opaque.sum()), "clear_vertices": int(clear.sum()), "vertices": n}
