"""The fast field: a dense density grid and a spherical-harmonics colour grid over the object box,
with an occupancy grid for empty-space skipping.

Density is sigma = softplus(raw + shift) / voxel_size, so a raw value of a few units makes one voxel
opaque whatever the scene's scale, and the shift makes a fresh grid nearly transparent
(alpha = ``alpha_init`` per marching step). Colour is sigmoid(sum_k SH_k(d) c_k) per channel.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from . import render
from .grid import trilinear
from .sh import num_coeffs, sh_basis


def contract(u: torch.Tensor) -> torch.Tensor:
    """(...,3) box coordinates (the box is [-1,1]^3) -> the cube [-2,2]^3: inside the box unchanged,
    outside squeezed along the ray from the centre so that n box half-sizes away lands at 2 - 1/n
    (mip-NeRF 360's contraction, in the max-norm so that the box maps onto itself)."""
    n = u.abs().amax(-1, keepdim=True)
    far = n > 1.0
    n_safe = torch.where(far, n, torch.ones_like(n))
    return torch.where(far, (2.0 - 1.0 / n_safe) * u / n_safe, u)


def lattice_points(aabb: torch.Tensor, res: tuple) -> torch.Tensor:
    """(prod(res),3) vertex positions of a grid of ``res`` vertices spanning the box ``aabb``, in the grids'
    flat row order (x slowest)."""
    axes = [torch.linspace(float(aabb[0, i]), float(aabb[1, i]), res[i], device=aabb.device) for i in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def over_cell_corners(vertices: torch.Tensor, pairwise) -> torch.Tensor:
    """(X,Y,Z) vertex values -> (X-1,Y-1,Z-1): ``pairwise`` (torch.maximum, torch.minimum) of each cell's 8
    corners, as three pairwise passes along z, y, x (a few elementwise passes instead of a pooling)."""
    r = pairwise(vertices[:, :, 1:], vertices[:, :, :-1])
    r = pairwise(r[:, 1:], r[:, :-1])
    return pairwise(r[1:], r[:-1])


class OutsideGrid(torch.nn.Module):
    """What lies beyond the object box, for photos without masks: a coarse density and colour grid over
    the contracted surroundings of the box it was made for (the first, unshrunk one), rendered along each
    ray from where the ray leaves the object grid's box out to infinity, and composited behind it.

    Without it the room, the table and the far wall had to be explained by density inside the object box
    (or by one colour per ray direction, which a ring of cameras cannot share): kermit's field reached
    26 dB on its training views and 17 dB held-out. Samples are even in s = 1 - t0 / t (even in disparity
    beyond t0); density is per unit of contracted length, so the intervals out to infinity stay finite."""

    def __init__(self, aabb: torch.Tensor, res: int, samples: int, alpha_init: float):
        super().__init__()
        aabb = aabb.double().float()
        self.register_buffer("centre", (aabb[0] + aabb[1]) / 2)
        self.register_buffer("half_size", (aabb[1] - aabb[0]) / 2)
        self.res, self.samples, self.alpha_init = int(res), int(samples), float(alpha_init)
        self.grid = torch.nn.Parameter(torch.zeros(1, 4, self.res, self.res, self.res))
        """Channel 0 raw density, 1-3 colour logits; grid_sample's (D,H,W) axes are (z,y,x)."""
        self.sky = torch.nn.Parameter(torch.zeros(3))
        """The colour of whatever the grid leaves transparent."""

    @property
    def shift(self) -> float:
        # a fresh grid: each of the ~samples intervals over the contracted length ~1 has alpha_init
        x = -math.log(1.0 - self.alpha_init) * self.samples
        return math.log(math.expm1(x))

    def points(self, rays_o, rays_d, t):
        """(R,S) distances -> (R,S,3) contracted coordinates in [-2,2]."""
        x = rays_o[:, None, :] + t[..., None] * rays_d[:, None, :]
        return contract((x - self.centre) / self.half_size)

    def render(self, rays_o: torch.Tensor, rays_d: torch.Tensor, t_start: torch.Tensor,
               jitter: torch.Tensor | None = None) -> torch.Tensor:
        """(R,3) colour behind ``t_start`` (R,) along each ray."""
        R, S = rays_o.shape[0], self.samples
        dev = rays_o.device
        edges = torch.arange(S + 1, device=dev, dtype=rays_o.dtype) / S
        u = jitter[:, None] if jitter is not None else torch.full((R, 1), 0.5, device=dev)
        s_mid = (torch.arange(S, device=dev, dtype=rays_o.dtype)[None] + u) / S
        t0 = t_start.clamp_min(1e-6)[:, None]
        far = 1.0 - 1e-6
        t_edges = t0 / (1.0 - edges.clamp(max=far))[None]
        t_mid = t0 / (1.0 - s_mid.clamp(max=far))
        pe = self.points(rays_o, rays_d, t_edges)
        delta = (pe[:, 1:] - pe[:, :-1]).norm(dim=-1)
        pm = self.points(rays_o, rays_d, t_mid)
        g = F.grid_sample(self.grid, (pm / 2.0).view(1, R, S, 1, 3), mode="bilinear", padding_mode="border",
                          align_corners=True)[0, :, :, :, 0]  # (4, R, S)
        sigma = F.softplus(g[0] + self.shift)
        weights, _, _ = render.render_weights(sigma, delta)
        rgb = (weights[..., None] * torch.sigmoid(g[1:]).permute(1, 2, 0)).sum(1)
        return rgb + (1.0 - weights.sum(-1, keepdim=True)) * torch.sigmoid(self.sky)

    def spec(self) -> dict:
        return {"res": self.res, "samples": self.samples, "alpha_init": self.alpha_init,
                "aabb": torch.stack([self.centre - self.half_size, self.centre + self.half_size]).tolist()}


class GridField(torch.nn.Module):
    kind = "grid"

    def __init__(self, aabb: torch.Tensor, res: tuple[int, int, int], sh_degree: int = 0,
                 alpha_init: float = 1e-2, step_voxels: float = 0.5, env_res: tuple[int, int] | None = None):
        super().__init__()
        self.register_buffer("aabb", aabb.clone().double().float())
        self.res = tuple(int(r) for r in res)
        self.sh_degree = int(sh_degree)
        self.step_voxels = float(step_voxels)
        self.alpha_init = float(alpha_init)
        n = math.prod(self.res)
        self.density = torch.nn.Parameter(torch.zeros(n, 1))
        self.colour = torch.nn.Parameter(torch.zeros(n, 3 * num_coeffs(self.sh_degree)))
        self.register_buffer("occupancy", torch.ones([r - 1 for r in self.res], dtype=torch.bool))
        self.touched: tuple[list, list] | None = None
        """While training: the corner indices read from (density, colour) this step."""
        self.env_res = tuple(int(r) for r in env_res) if env_res else None
        self.env = torch.nn.Parameter(torch.zeros(3, *self.env_res)) if self.env_res else None
        """Without masks: the colour behind the box by ray direction (an equirectangular map), so that what
        the photos show beyond the object (the far side of a camera ring, a wall) need not be explained
        by density inside the box. Cameras on a ring look in different directions, so each one's
        background lands on its own part of the map."""
        self.outside: OutsideGrid | None = None
        """Without masks, optionally: the surroundings of the box (OutsideGrid), behind it on every ray."""

    # ------------------------------------------------------------------ geometry of the grid
    @property
    def voxel_size(self) -> float:
        ext = (self.aabb[1] - self.aabb[0]).double()
        return float((ext / torch.tensor(self.res, dtype=torch.float64, device=ext.device).sub(1)).max())

    @property
    def step(self) -> float:
        """Marching step along rays (normalised units)."""
        return self.voxel_size * self.step_voxels

    @property
    def shift(self) -> float:
        x = -math.log(1.0 - self.alpha_init) / self.step_voxels
        return math.log(math.expm1(x))

    def to_grid(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.aabb[0], self.aabb[1]
        scale = (torch.tensor(self.res, device=x.device, dtype=x.dtype) - 1) / (hi - lo)
        return (x - lo) * scale

    def params(self) -> int:
        """Every learnt value: the two grids, and the environment map or the outside grid behind them."""
        extra = (self.env.numel() if self.env is not None else 0) + \
            (sum(p.numel() for p in self.outside.parameters()) if self.outside is not None else 0)
        return self.density.numel() + self.colour.numel() + extra

    # ------------------------------------------------------------------ evaluation
    def sigma(self, x: torch.Tensor, grid_grad: bool = True) -> torch.Tensor:
        """Density at (M,3) points; ``grid_grad=False`` reads a detached grid, so that a gradient taken
        through it (the depth stage's normals) reaches the points only, not a grid-sized buffer."""
        grid = self.density if grid_grad else self.density.detach()
        raw = trilinear(grid, self.res, self.to_grid(x), self.touched[0] if self.touched else None)[:, 0]
        return F.softplus(raw + self.shift) / self.voxel_size

    def rgb(self, x: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        coef = trilinear(self.colour, self.res, self.to_grid(x), self.touched[1] if self.touched else None).view(len(x), 3, num_coeffs(self.sh_degree))
        basis = sh_basis(dirs, self.sh_degree)
        return torch.sigmoid((coef * basis[:, None, :]).sum(-1))

    def background_rgb(self, dirs: torch.Tensor) -> torch.Tensor:
        """(R,3) colour of the environment map in the (R,3) ray directions."""
        d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        lon = torch.atan2(d[:, 1], d[:, 0]) / math.pi  # -1..1
        lat = torch.asin(d[:, 2].clamp(-1.0, 1.0)) / (0.5 * math.pi)  # -1..1
        grid = torch.stack([lon, lat], -1).view(1, -1, 1, 2).to(self.env.dtype)
        out = F.grid_sample(self.env[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
        return torch.sigmoid(out[0, :, :, 0].T)

    def behind(self, rays_o, rays_d, near, background, jitter=None):
        """The (R,3) or (3,) colour each ray meets behind the grid's box: the environment map, the
        outside grid from where the ray leaves the box, or ``background``."""
        if self.env is not None:
            return self.background_rgb(rays_d)
        if self.outside is not None:
            _, t_exit, hit = render.ray_aabb(rays_o, rays_d, self.aabb)
            return self.outside.render(rays_o, rays_d, torch.where(hit, torch.maximum(t_exit, near), near), jitter)
        return background

    # ------------------------------------------------------------------ capacity changes
    @torch.no_grad()
    def resample(self, aabb: torch.Tensor, res: tuple[int, int, int]) -> None:
        """Re-grid over a new box and resolution (coarse-to-fine, shrinking to the occupied box)."""
        res = tuple(int(r) for r in res)
        pts = lattice_points(aabb.to(self.aabb.device), res)
        g = self.to_grid(pts)
        dens, col = [], []
        for chunk in torch.split(g, 1 << 18):
            dens.append(trilinear(self.density, self.res, chunk))
            col.append(trilinear(self.colour, self.res, chunk))
        # a vertex outside the old box reads the old boundary; make it empty instead
        outside = ((pts < self.aabb[0]) | (pts > self.aabb[1])).any(-1)
        old_voxel = self.voxel_size
        self.aabb = aabb.to(self.aabb)
        self.res = res
        d = self.regridded(torch.cat(dens), old_voxel / self.voxel_size)
        d[outside] = self.empty_value
        self.density = torch.nn.Parameter(d.contiguous())
        self.colour = torch.nn.Parameter(torch.cat(col).contiguous())
        self.occupancy = torch.ones([r - 1 for r in res], dtype=torch.bool, device=self.aabb.device)

    empty_value = -20.0
    """The first channel's value for empty space where a re-grid has nothing to read."""

    def regridded(self, values: torch.Tensor, voxel_ratio: float) -> torch.Tensor:
        """The first channel read at a new grid's vertices, in the new grid's units (old voxel / new voxel
        = ``voxel_ratio``): raw density is per voxel already (sigma divides by the voxel size)."""
        return values

    @torch.no_grad()
    def raise_sh_degree(self, degree: int) -> None:
        k_old, k_new = num_coeffs(self.sh_degree), num_coeffs(degree)
        c = self.colour.view(-1, 3, k_old)
        extra = torch.zeros(c.shape[0], 3, k_new - k_old, device=c.device)
        self.colour = torch.nn.Parameter(torch.cat([c, extra], -1).reshape(c.shape[0], -1).contiguous())
        self.sh_degree = degree

    @torch.no_grad()
    def cell_max_raw(self) -> torch.Tensor:
        """The largest raw density over each cell's 8 corners, as three pairwise maxima (along z, y, x):
        a few elementwise passes instead of max_pool3d, which was most of an occupancy update."""
        return over_cell_corners(self.density.view(*self.res), torch.maximum)

    @torch.no_grad()
    def cell_max_alpha(self) -> torch.Tensor:
        """Largest alpha one marching step can reach inside each cell: trilinear interpolation never
        exceeds its 8 corners and softplus is monotone, so the max over corners is exact."""
        sigma = F.softplus(self.cell_max_raw() + self.shift) / self.voxel_size
        return -torch.expm1(-sigma * self.step)

    @torch.no_grad()
    def cells_above(self, alpha: float) -> torch.Tensor:
        """cell_max_alpha() > alpha, compared on the raw density: alpha, softplus and the shift are
        monotone, so the threshold moves to raw = log(expm1(-log(1 - alpha) / step_voxels)) - shift."""
        y = -math.log1p(-alpha) / self.step_voxels
        return self.cell_max_raw() > math.log(math.expm1(y)) - self.shift

    def cell_centres(self) -> torch.Tensor:
        lo, hi = self.aabb[0], self.aabb[1]
        cells = [r - 1 for r in self.res]
        axes = [lo[i] + (torch.arange(cells[i], device=lo.device) + 0.5) * (hi[i] - lo[i]) / cells[i]
                for i in range(3)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    # ------------------------------------------------------------------ serialisation
    @staticmethod
    def spec_arguments(spec: dict) -> dict:
        """A subclass's own constructor arguments, from its spec."""
        return {}

    def spec(self) -> dict:
        return {"kind": self.kind, "res": list(self.res), "sh_degree": self.sh_degree,
                "aabb": self.aabb.tolist(), "alpha_init": self.alpha_init, "step_voxels": self.step_voxels,
                "env_res": list(self.env_res) if self.env_res else None,
                "outside": self.outside.spec() if self.outside is not None else None}

    @classmethod
    def from_spec(cls, spec: dict) -> "GridField":
        field = cls(torch.tensor(spec["aabb"]), tuple(spec["res"]), spec["sh_degree"], spec["alpha_init"],
                    spec["step_voxels"], spec.get("env_res"), **cls.spec_arguments(spec))
        out = spec.get("outside")
        if out:
            field.outside = OutsideGrid(torch.tensor(out["aabb"]), out["res"], out["samples"], out["alpha_init"])
        return field


class SDFGridField(GridField):
    """The same grid with a signed distance instead of a raw density (VolSDF): the first channel is the
    distance to the surface in voxels (positive outside), sigma = Psi_beta(-sdf) / beta with Psi_beta the
    Laplace CDF, beta learnt in voxels (never below half a voxel, the marching step, or the quadrature
    misses the surface's rise). The surface is then a level set the eikonal term keeps a distance, not
    wherever the density happens to pile up. It renders through render_grid's torch path: the compiled
    kernel knows softplus only."""

    kind = "sdf"

    def __init__(self, aabb, res, sh_degree=0, alpha_init=1e-2, step_voxels=0.5, env_res=None,
                 beta_voxels: float = 1.0):
        super().__init__(aabb, res, sh_degree, alpha_init, step_voxels, env_res)
        self.log_beta = torch.nn.Parameter(torch.tensor(math.log(max(beta_voxels, 0.5 * step_voxels + 1e-6))))
        with torch.no_grad():
            self.density.copy_(self.sphere_sdf())

    @property
    def beta(self) -> torch.Tensor:
        """Beta in normalised units."""
        return self.log_beta.exp().clamp_min(0.5 * self.step_voxels) * self.voxel_size

    def sphere_sdf(self) -> torch.Tensor:
        """(N,1) distance in voxels to the sphere inscribed in the box at half its smallest half-size: the
        start without seeds (VolSDF's), a blob the photos carve."""
        pts = self.vertex_points()
        centre = (self.aabb[0] + self.aabb[1]) / 2
        radius = 0.5 * float(((self.aabb[1] - self.aabb[0]) / 2).min())
        return (((pts - centre).norm(dim=-1) - radius) / self.voxel_size)[:, None]

    def vertex_points(self) -> torch.Tensor:
        return lattice_points(self.aabb, self.res)

    def sigma(self, x: torch.Tensor, grid_grad: bool = True) -> torch.Tensor:
        grid = self.density if grid_grad else self.density.detach()
        sdf = trilinear(grid, self.res, self.to_grid(x), self.touched[0] if self.touched else None)[:, 0]
        return render.sdf_density(sdf * self.voxel_size, self.beta)

    empty_value = 4.0
    """Outside the surface, a few voxels: a vertex outside the old box after a re-grid."""

    def regridded(self, values: torch.Tensor, voxel_ratio: float) -> torch.Tensor:
        """Distances stay distances: in voxels of the new grid."""
        return values * voxel_ratio

    def cell_min_sdf(self) -> torch.Tensor:
        return over_cell_corners(self.density.view(*self.res), torch.minimum)

    @torch.no_grad()
    def cell_max_alpha(self) -> torch.Tensor:
        """Density falls as the distance grows, and trilinear interpolation stays within the corners: the
        smallest corner's distance gives a cell's largest density."""
        sigma = render.sdf_density(self.cell_min_sdf() * self.voxel_size, self.beta)
        return -torch.expm1(-sigma * self.step)

    @torch.no_grad()
    def cells_above(self, alpha: float) -> torch.Tensor:
        return self.cell_max_alpha() > alpha

    def eikonal_rows(self, rows: torch.Tensor, weight: float) -> tuple[torch.Tensor, float]:
        """The eikonal term's gradient on ``rows`` (vertex indices), neighbours held as the TV pull holds
        them: per row, the forward-difference gradient g (voxels per voxel, so |g| = 1 on a distance)
        and d/ds of weight / M * sum (|g| - 1)^2. Returns (the (M,1) gradient, the term's mean)."""
        res, strides = self.res, (self.res[1] * self.res[2], self.res[2], 1)
        ijk = torch.stack([rows // strides[0], (rows // strides[1]) % res[1], rows % res[2]], 1)
        inner = ((ijk < torch.tensor(res, device=rows.device) - 1).all(1))
        r = rows[inner]
        s = self.density.detach()[:, 0]
        g = torch.stack([s[r + strides[d]] - s[r] for d in range(3)], 1)
        n = g.norm(dim=1).clamp_min(1e-9)
        term = (n - 1.0) ** 2
        grad = torch.zeros(len(rows), 1, device=rows.device)
        # d|g|/ds_v = -sum_d g_d / |g|: s_v enters every forward difference with a minus sign
        grad[inner, 0] = 2.0 * (n - 1.0) * (-g.sum(1) / n) * (weight / max(len(r), 1))
        return grad, float(term.mean()) if len(r) else 0.0

    def spec(self) -> dict:
        return dict(super().spec(), beta_voxels=float(self.log_beta.detach().exp()))

    @staticmethod
    def spec_arguments(spec: dict) -> dict:
        return {"beta_voxels": spec.get("beta_voxels", 1.0)}


# ---------------------------------------------------------------------------------- marching


def march(field: GridField, rays_o: torch.Tensor, rays_d: torch.Tensor, near: torch.Tensor,
          far: torch.Tensor, jitter: torch.Tensor | None = None, max_samples: int = 4096):
    """Samples at a fixed step inside the box, kept only in occupied cells.

    Returns ray_ids (M,), t (M,) interval centres, and the padded layout (pos (M,) flat index into
    (R, K), K) with each ray's samples in order, so that transmittance is an ordinary cumsum.
    """
    R = rays_o.shape[0]
    dev = rays_o.device
    t0, t1, hit = render.ray_aabb(rays_o, rays_d, field.aabb)
    t0 = torch.maximum(t0, near)
    t1 = torch.minimum(t1, far)
    hit = hit & (t1 > t0)
    step = field.step
    if not bool(hit.any()):
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return empty, torch.zeros(0, device=dev), empty, 1
    S = min(int(math.ceil(float((t1 - t0)[hit].max()) / step)) + 1, max_samples)
    u = jitter[:, None] if jitter is not None else torch.full((R, 1), 0.5, device=dev)
    t = t0[:, None] + (torch.arange(S, device=dev, dtype=t0.dtype)[None] + u) * step
    valid = hit[:, None] & (t < t1[:, None])
    ray_ids, col = valid.nonzero(as_tuple=True)
    ts = t[ray_ids, col]
    pts = rays_o[ray_ids] + ts[:, None] * rays_d[ray_ids]
    cells = torch.tensor(field.occupancy.shape, device=dev)
    lo, hi = field.aabb[0], field.aabb[1]
    c = ((pts - lo) / (hi - lo) * cells).floor().long()
    c = torch.minimum(c.clamp_min(0), cells - 1)
    occ = field.occupancy[c[:, 0], c[:, 1], c[:, 2]]
    ray_ids, ts = ray_ids[occ], ts[occ]
    counts = torch.bincount(ray_ids, minlength=R)
    K = max(int(counts.max()) if len(counts) else 1, 1)
    starts = torch.cumsum(counts, 0) - counts
    pos = ray_ids * K + (torch.arange(len(ray_ids), device=dev) - starts[ray_ids])
    return ray_ids, ts, pos, K


def _occupancy_blocks(field, k) -> torch.Tensor:
    """The kernels' coarse occupancy (per 8^3 cells) for the field's occupancy grid, built once per grid:
    the trainer replaces the grid when it updates it, so the tensor object and its in-place version
    say when it changed."""
    occ = field.occupancy
    cached = getattr(field, "_blocks_cache", None)
    if cached is not None and cached[0] is occ and cached[1] == occ._version:
        return cached[2]
    blocks = k.occupancy_blocks(occ.contiguous())
    field._blocks_cache = (occ, occ._version, blocks)
    return blocks


class _FusedRender(torch.autograd.Function):
    """The compiled march-and-composite (kernels/render_ops.cpp): rgb before the background, opacity,
    (without gradient) the expected and median depth, and (where a gradient is taken, else 0) the
    distortion loss per ray."""

    @staticmethod
    def forward(ctx, density, colour, field, rays_o, rays_d, near, far, jitter, colour_weight_threshold,
                terminate, save, touched):
        from .kernels import load

        k = load()
        aabb = [float(v) for v in field.aabb.reshape(-1).tolist()]
        res = list(field.res)
        out = k.render_forward(density.detach(), colour.detach(), field.occupancy.contiguous(),
                               _occupancy_blocks(field, k), rays_o, rays_d,
                               near, far, jitter if jitter is not None else rays_o.new_zeros(0), aabb, res,
                               field.shift, field.voxel_size, field.step, field.sh_degree,
                               colour_weight_threshold, render.T_TERMINATE, terminate, 4096, save)
        rgb, opacity, stats, depth_expected, depth_median, distortion = out[:6]
        ctx.mark_non_differentiable(stats, depth_expected, depth_median)
        ctx.consts = (res, field.voxel_size, field.step, field.sh_degree)
        ctx.buffers = (getattr(density, "row_grad", None), getattr(colour, "row_grad", None))
        ctx.marks = None
        if save:
            if touched is not None:
                # the backward fills these with the rows it wrote (RowAdam reads them as row masks)
                ctx.marks = (torch.zeros(len(density), dtype=torch.bool), torch.zeros(len(colour), dtype=torch.bool))
                touched[0].append(ctx.marks[0])
                touched[1].append(ctx.marks[1])
            ctx.save_for_backward(rays_d, *out[6:])
        return rgb, opacity, stats, depth_expected, depth_median, distortion

    @staticmethod
    def backward(ctx, grad_rgb, grad_opacity, _stats, _de, _dm, grad_distortion):
        from .kernels import load

        res, voxel, step, degree = ctx.consts
        rays_d, *saved = ctx.saved_tensors
        n = len(saved[2])  # the base index of each saved sample
        if grad_distortion is None:
            grad_distortion = grad_rgb.new_zeros(0)
        n_rows = res[0] * res[1] * res[2]
        C = 3 * (degree + 1) ** 2
        gd, gc = ctx.buffers
        dense = gd is None or gc is None
        if dense:
            gd, gc = torch.zeros(n_rows, 1), torch.zeros(n_rows, C)
        marks = ctx.marks or (torch.zeros(n_rows, dtype=torch.bool), torch.zeros(n_rows, dtype=torch.bool))
        finite = (True, True)
        if n:
            finite = load().render_backward(grad_rgb, grad_opacity, grad_distortion, rays_d, *saved, res, voxel, step, degree, gd, gc,
                                            *marks)
        for mark, ok in zip(marks, finite):
            mark.finite = bool(ok)  # every row it marks, it wrote and checked: RowAdam need not scan them again
        if dense:
            return gd, gc, *([None] * 10)
        return (None,) * 12


def fused_render_applies(field: GridField, rays_o: torch.Tensor) -> bool:
    """Whether the compiled render can take this batch (CPU float32, a degree it shades)."""
    from .grid import fused_ops

    if field.kind != "grid":
        return False
    k = fused_ops(field.density, field.colour, rays_o)
    return k is not None and field.sh_degree <= 2 and hasattr(k, "render_forward")


def render_grid_fused(field: GridField, rays_o, rays_d, near, far, background, jitter=None,
                      colour_weight_threshold: float = 1e-4, terminate: bool | None = None):
    """render_grid's rgb and opacity through the compiled kernel. With ``terminate`` a ray stops once
    its transmittance is below render.T_TERMINATE: no sample behind could take colour, and the opacity
    left out is below that (the torch path marches on and adds it). By default it stops only where no
    gradient is taken: in training, the samples behind a surface still get their (tiny) gradient, and
    Adam, which normalises it, moves them as the torch path does; stopping there cost 0.4 dB held-out
    at 600 steps on the sample."""
    background = field.behind(rays_o, rays_d, near, background, jitter)
    save = torch.is_grad_enabled() and (field.density.requires_grad or field.colour.requires_grad)
    if terminate is None:
        terminate = not save
    rgb, opacity, stats, depth_expected, depth_median, distortion = _FusedRender.apply(
        field.density, field.colour, field, rays_o.contiguous(), rays_d.contiguous(), near.contiguous(),
        far.contiguous(), jitter, colour_weight_threshold, terminate, save, field.touched)
    rgb = rgb + (1.0 - opacity)[:, None] * background
    out = {"rgb": rgb, "opacity": opacity, "samples": int(stats[0]), "colour_samples": int(stats[1]),
           "depth_expected": depth_expected, "depth_median": depth_median}
    if save:
        out["distortion"] = distortion  # the kernel sums it only where it keeps the samples for a backward
    return out


def render_grid(field: GridField, rays_o, rays_d, near, far, background, jitter=None,
                colour_weight_threshold: float = 1e-4, want_depth: bool = False, want_distortion: bool = False,
                depth_target: torch.Tensor | None = None, depth_sigma: float = 1.0,
                terminate: bool | None = None):
    """Volume-render a batch of rays through the grid field.

    Colour is evaluated only where the weight exceeds ``colour_weight_threshold`` (this is where
    early ray termination happens: behind T < 1e-4 every weight is below it). A field with an
    environment map takes the background from it, whatever ``background`` says. With ``depth_target``
    (R,) ray distances, out["depth_loss"] (R,) is sum_i w_i (t_i - t*)^2 / sigma^2 + (1 - opacity)^2:
    the weight pulled into one opaque layer at t* (DS-NeRF's aim, in a form without a log).

    Colour, opacity, (where no gradient is taken) depth and (where one is) the distortion go through the
    compiled kernel where it applies (render_grid_fused, with ``terminate``); this torch code is its
    reference, and the path for the depth loss, a depth with gradients, the distortion without one, and
    CUDA.
    """
    grad = torch.is_grad_enabled() and (field.density.requires_grad or field.colour.requires_grad)
    if (not ((want_distortion and not grad) or depth_target is not None or (want_depth and grad))
            and fused_render_applies(field, rays_o)):
        return render_grid_fused(field, rays_o, rays_d, near, far, background, jitter, colour_weight_threshold,
                                 terminate)
    R = rays_o.shape[0]
    background = field.behind(rays_o, rays_d, near, background, jitter)
    ray_ids, ts, pos, K = march(field, rays_o, rays_d, near, far, jitter)
    pts = rays_o[ray_ids] + ts[:, None] * rays_d[ray_ids]
    sigma = field.sigma(pts) if len(pts) else torch.zeros(0, device=rays_o.device)
    sigma_pad = torch.zeros(R * K, device=rays_o.device, dtype=sigma.dtype).index_put((pos,), sigma).view(R, K)
    delta = torch.full_like(sigma_pad, field.step)
    weights, transmittance, _ = render.render_weights(sigma_pad, delta)
    w = weights.reshape(-1)[pos]
    T = transmittance.reshape(-1)[pos]
    live = (w > colour_weight_threshold) & render.live_samples(T)
    rgb_s = field.rgb(pts[live], rays_d[ray_ids[live]])
    rgb = torch.zeros(R, 3, device=rays_o.device, dtype=rgb_s.dtype).index_add(
        0, ray_ids[live], w[live, None] * rgb_s)
    opacity = render.accumulated_opacity(weights)
    rgb = rgb + (1.0 - opacity)[:, None] * background
    out = {"rgb": rgb, "opacity": opacity, "samples": len(ts), "colour_samples": int(live.sum())}
    if depth_target is not None:
        err = (ts - depth_target[ray_ids]) ** 2 / (depth_sigma ** 2)
        spread = torch.zeros(R, device=rays_o.device, dtype=err.dtype).index_add(0, ray_ids,
                                                                               weights.reshape(-1)[pos] * err)
        out["depth_loss"] = spread + (1.0 - opacity) ** 2
    if want_distortion:
        t_mid = torch.zeros(R * K, device=rays_o.device, dtype=ts.dtype).index_put((pos,), ts).view(R, K)
        out["distortion"] = render.distortion_loss(weights, t_mid, delta)
    if want_depth:
        t_pad = torch.zeros(R * K, device=rays_o.device).index_put((pos,), ts).view(R, K)
        # padding repeats each ray's last t so the intervals stay ordered
        last = torch.where(pos.new_zeros(R, K).reshape(-1).index_put((pos,), torch.ones_like(pos)).view(R, K) > 0,
                           t_pad, torch.full_like(t_pad, -math.inf)).cummax(1).values
        t_pad = torch.where(torch.isfinite(last), last, torch.zeros_like(last))
        half = 0.5 * field.step
        out["depth_expected"] = render.expected_depth(weights, t_pad - half, t_pad + half)
        out["depth_median"] = render.median_depth(sigma_pad, t_pad - half, t_pad + half, fallback=0.0)
        out["weights"], out["t_pad"], out["pos"], out["ray_ids"], out["ts"] = weights, t_pad, pos, ray_ids, ts
    return out
