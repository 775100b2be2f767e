"""Dense vertex grids read by trilinear interpolation, with a hand-written backward.

PyTorch's 3-D ``grid_sample`` runs its backward on one core here and the autograd of plain
advanced indexing goes through a general ``index_put``; gathering the 8 corners ourselves and
scattering the gradient with one ``index_add_`` is several times faster on the CPU and equally fast
on CUDA. Grids are stored flat, (N, C) with N = Rx*Ry*Rz vertices in C order, so one gather reads all
channels of a corner at once.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _corners(xyz: torch.Tensor, res: tuple[int, int, int]):
    """Vertex coordinates (M,3) -> flat corner indices (M,8), trilinear weights (M,8), fractions (M,3),
    and the 0/1 corner offsets (8,3)."""
    dev = xyz.device
    hi = torch.tensor([r - 1 for r in res], device=dev, dtype=xyz.dtype)
    xyz = torch.minimum(xyz.clamp_min(0.0), hi)
    base = torch.minimum(xyz.floor(), (hi - 1).clamp_min(0)).to(torch.long)
    frac = xyz - base.to(xyz.dtype)
    strides = torch.tensor([res[1] * res[2], res[2], 1], device=dev, dtype=torch.long)
    offs = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=dev)
    idx = (base @ strides)[:, None] + (offs @ strides)[None, :]
    wx = torch.stack([1 - frac, frac], 1)  # (M, 2, 3): weight of offset 0/1 per axis
    w = wx[:, offs[:, 0], 0] * wx[:, offs[:, 1], 1] * wx[:, offs[:, 2], 2]
    return idx, w, frac, offs


def fused_ops(*tensors):
    """The compiled kernels, where they apply (CPU float32), else None."""
    if not all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors):
        return None
    from .kernels import load

    return load()


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid, xyz, res, touched):
        ctx.res = res
        k = fused_ops(grid, xyz)
        if k is not None:
            xyz = xyz.detach().contiguous()
            out, idx = k.trilinear_forward(grid.detach(), xyz, *res)
            if touched is not None:
                touched.append(idx)
            ctx.fused = True
            # a grid that a RowAdam optimises takes its gradient in the optimiser's persistent buffer
            ctx.row_grad = getattr(grid, "row_grad", None)
            ctx.save_for_backward(grid, xyz)
            return out
        ctx.fused = False
        idx, w, frac, offs = _corners(xyz.detach(), res)
        if touched is not None:
            touched.append(idx)
        out = torch.einsum("mk,mkc->mc", w, grid[idx])
        ctx.save_for_backward(grid, idx, w, frac, offs)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        if ctx.fused:
            from .kernels import load

            k = load()
            grid, xyz = ctx.saved_tensors
            g = grad_out.contiguous()
            grad_grid = None
            if ctx.needs_input_grad[0] and ctx.row_grad is not None:
                k.trilinear_backward_grid_into(ctx.row_grad, g, xyz, *ctx.res)
            elif ctx.needs_input_grad[0]:
                grad_grid = k.trilinear_backward_grid(g, xyz, *ctx.res)
            grad_xyz = k.trilinear_backward_xyz(grid.detach(), g, xyz, *ctx.res) if ctx.needs_input_grad[1] else None
            return grad_grid, grad_xyz, None, None
        grid, idx, w, frac, offs = ctx.saved_tensors
        grad_grid = grad_xyz = None
        C = grid.shape[1]
        if ctx.needs_input_grad[0]:
            contrib = (w[:, :, None] * grad_out[:, None, :]).reshape(-1, C)
            grad_grid = torch.zeros_like(grid).index_add_(0, idx.reshape(-1), contrib)
        if ctx.needs_input_grad[1]:
            vals = torch.einsum("mkc,mc->mk", grid[idx], grad_out)  # (M,8)
            wx = torch.stack([1 - frac, frac], 1)
            sign = offs.to(frac.dtype) * 2 - 1  # d w_axis / d frac = +1 for offset 1, -1 for 0
            parts = []
            for d in range(3):
                others = [e for e in range(3) if e != d]
                dw = sign[:, d] * wx[:, offs[:, others[0]], others[0]] * wx[:, offs[:, others[1]], others[1]]
                parts.append((dw * vals).sum(1))
            grad_xyz = torch.stack(parts, 1)
        return grad_grid, grad_xyz, None, None


def trilinear(grid: torch.Tensor, res: tuple[int, int, int], xyz: torch.Tensor,
              touched: list | None = None) -> torch.Tensor:
    """Interpolate a flat (N,C) vertex grid of shape ``res`` at (M,3) vertex coordinates -> (M,C).

    Coordinates are clamped to the grid, so points on or outside its faces read the boundary value.
    ``touched``, when given, receives the (M,8) corner indices read (for the row-sparse optimiser).
    """
    return _Trilinear.apply(grid, xyz, tuple(int(r) for r in res), touched)


class RowAdam:
    """Adam on the rows of flat grids that the step read (lazy Adam): a step costs the touched
    vertices, not the whole grid. Rows are found from the corner indices the reads recorded.

    ``step`` returns False, and changes nothing, when a touched gradient is not finite.

    With the compiled kernels, trilinear reads put their gradient in a buffer per grid (``p.row_grad``)
    instead of a fresh dense (N, C) tensor each step, and the step clears the rows it used: a step
    then costs what it touched, not N (the dense tensor's allocation and zeroing was the largest
    single cost of a small batch). Other losses on the grid (total variation) still arrive in p.grad.
    """

    def __init__(self, params: list, lrs: list, betas=(0.9, 0.99), eps=1e-15, bounds: list | None = None):
        """``bounds``: per parameter, None or (lo, hi): every value a step moves is clamped to it, so that a
        finite but exploding value cannot become inf in the next step (rows the step did not move were
        clamped when they last moved)."""
        self.params, self.lrs, self.base_lrs = list(params), list(lrs), list(lrs)
        self.bounds = [b if b is not None else (-math.inf, math.inf) for b in (bounds or [None] * len(self.params))]
        self.betas, self.eps = betas, eps
        self.t = 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        if fused_ops(*self.params) is not None:
            for p in self.params:
                p.row_grad = torch.zeros_like(p, memory_format=torch.contiguous_format).detach()

    def zero_grad(self):
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, touched: list[list]) -> bool:
        k = fused_ops(*self.params)
        if k is not None and all(getattr(p, "row_grad", None) is not None for p in self.params):
            return self._step_fused(k, touched)
        rows_all, grads = [], []
        for p, tl in zip(self.params, touched):
            if p.grad is None or not tl:
                rows_all.append(None)
                grads.append(None)
                continue
            mark = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
            for idx in tl:
                mark[idx.reshape(-1)] = True
            rows = mark.nonzero().squeeze(1)
            g = p.grad[rows]
            if not bool(torch.isfinite(g).all()):
                return False
            rows_all.append(rows)
            grads.append(g)
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for i, (p, rows, g) in enumerate(zip(self.params, rows_all, grads)):
            if rows is None:
                continue
            m = self.m[i][rows].mul_(b1).add_(g, alpha=1 - b1)
            v = self.v[i][rows].mul_(b2).addcmul_(g, g, value=1 - b2)
            self.m[i][rows] = m
            self.v[i][rows] = v
            lo, hi = self.bounds[i]
            p[rows] = (p[rows] - self.lrs[i] * (m / c1) / ((v / c2).sqrt_() + self.eps)).clamp_(lo, hi)
        return True

    def _step_fused(self, k, touched: list[list]) -> bool:
        marks, dense = [], []
        for p, tl in zip(self.params, touched):
            dense.append(p.grad is not None)
            if p.grad is not None:
                p.row_grad += p.grad
            if tl and len(tl) == 1 and p.grad is None and getattr(tl[0], "finite", None) is not None:
                marks.append((tl[0], tl[0].finite))  # the render kernel's mask alone, checked as it was written
            else:
                marks.append(k.touched_rows(p.row_grad, list(tl)) if tl else None)
        if not all(bool(m[1]) for m in marks if m is not None):
            for p in self.params:
                p.row_grad.zero_()
            return False
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for i, (p, mark) in enumerate(zip(self.params, marks)):
            if mark is not None:
                k.row_adam_update(p.data, p.row_grad, self.m[i], self.v[i], mark[0], self.lrs[i], b1, b2, c1, c2,
                                  self.eps, True, *self.bounds[i])
            if dense[i] or mark is None:
                p.row_grad.zero_()  # a dense gradient may have rows no read touched: none may carry over
        return True

    def state_dict(self) -> dict:
        return {"t": self.t, "m": self.m, "v": self.v, "lrs": self.lrs}

    def load_state_dict(self, st: dict) -> None:
        self.t = int(st["t"])
        self.m = [x.to(p.device) for x, p in zip(st["m"], self.params)]
        self.v = [x.to(p.device) for x, p in zip(st["v"], self.params)]
        self.lrs = list(st["lrs"])


def upsample(grid: torch.Tensor, res: tuple, new_res: tuple) -> torch.Tensor:
    """Trilinear resampling of a flat vertex grid to another resolution over the same box."""
    C = grid.shape[1]
    vol = grid.T.reshape(1, C, *res)
    out = F.interpolate(vol, size=tuple(new_res), mode="trilinear", align_corners=True)
    return out.reshape(C, -1).T.contiguous()


def tv_gradient_rows(grid: torch.Tensor, res: tuple, rows: torch.Tensor, weight: float) -> torch.Tensor:
    """The total-variation gradient on the given rows (the reference for the kernel's tv_add_rows):
    weight / M * sum over each row's 6 grid neighbours of (g_v - g_n), M = len(rows): the gradient of
    weight / (2M) * sum_v sum_n |g_v - g_n|^2 with the neighbours held, a Laplacian pull on the rows a
    step read, so that it costs what the step touched (the autograd version reached all N rows)."""
    strides = (res[1] * res[2], res[2], 1)
    ijk = torch.stack([rows // strides[0], (rows // strides[1]) % res[1], rows % res[2]], 1)
    g = grid[rows]
    acc = torch.zeros_like(g)
    for d in range(3):
        for sign, ok in ((1, ijk[:, d] < res[d] - 1), (-1, ijk[:, d] > 0)):
            acc[ok] += g[ok] - grid[rows[ok] + sign * strides[d]]
    return acc * (weight / max(len(rows), 1))


def total_variation(grid: torch.Tensor, res: tuple, vertex_ids: torch.Tensor) -> torch.Tensor:
    """Mean squared difference between the given vertices and their +x, +y, +z neighbours."""
    strides = (res[1] * res[2], res[2], 1)
    ijk = torch.stack([vertex_ids // strides[0], (vertex_ids // strides[1]) % res[1], vertex_ids % res[2]], 1)
    total = grid.new_zeros(())
    for d in range(3):
        ok = ijk[:, d] < res[d] - 1
        a = vertex_ids[ok]
        total = total + ((grid[a + strides[d]] - grid[a]) ** 2).mean() if ok.any() else total
    return total / 3
