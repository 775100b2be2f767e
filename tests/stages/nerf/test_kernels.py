"""The fused C++ grid kernels against the pure-torch reference (stages/nerf/grid.py): forward values and
gradients to 1e-5 on random inputs, points outside and on the faces of the grid, whole volume renders
with the hard cases of test_render.py (huge and zero densities, rays that miss, far-from-origin boxes),
and the row-sparse Adam step. Skips only where the kernels cannot be built, and says why."""
from __future__ import annotations

import math

import pytest
import torch

from stages.nerf import kernels
from stages.nerf.field import GridField, render_grid
from stages.nerf.grid import RowAdam, trilinear

pytestmark = pytest.mark.skipif(kernels.load() is None, reason=f"grid kernels: {kernels.status()}")


def _both(fn):
    """fn() with the fused kernels, then with the pure-torch path."""
    fused = fn()
    with kernels.pure_torch():
        ref = fn()
    return fused, ref


def _close(a, b, tol=1e-5):
    scale = max(1.0, float(b.abs().max())) if b.numel() else 1.0
    assert a.shape == b.shape
    assert torch.allclose(a, b, atol=tol * scale, rtol=tol), float((a - b).abs().max())


@pytest.mark.parametrize("channels", [1, 3, 27])
def test_trilinear_values_and_gradients_match_the_reference(channels):
    g = torch.Generator().manual_seed(channels)
    res = (7, 5, 9)
    grid0 = torch.randn(math.prod(res), channels, generator=g)
    # inside, outside on every side, exactly on vertices and on the far faces
    xyz0 = torch.cat([torch.rand(3000, 3, generator=g) * torch.tensor([6.0, 4.0, 8.0]),
                      torch.rand(500, 3, generator=g) * 20 - 7,
                      torch.randint(0, 5, (200, 3), generator=g).float(),
                      torch.tensor([[6.0, 4.0, 8.0], [0.0, 0.0, 0.0], [6.0, 0.0, 8.0]])])
    upstream = torch.randn(len(xyz0), channels, generator=g)

    def run():
        grid = grid0.clone().requires_grad_(True)
        xyz = xyz0.clone().requires_grad_(True)
        touched = []
        out = trilinear(grid, res, xyz, touched)
        (out * upstream).sum().backward()
        return out.detach(), grid.grad, xyz.grad, touched[0]

    (o, gg, gx, idx), (o_ref, gg_ref, gx_ref, idx_ref) = _both(run)
    _close(o, o_ref)
    _close(gg, gg_ref)
    _close(gx, gx_ref)
    assert torch.equal(idx, idx_ref)


def test_trilinear_gradcheck_through_the_kernels():
    """The kernels are float32; their gradient still agrees with finite differences of themselves."""
    res = (4, 4, 4)
    grid = torch.randn(64, 2, requires_grad=True)
    xyz = torch.rand(20, 3) * 3

    def f(gr):
        return trilinear(gr, res, xyz)

    eps = 1e-2
    out = f(grid)
    (out.sum()).backward()
    for row in (0, 21, 42, 63):
        for c in range(2):
            bumped = grid.detach().clone()
            bumped[row, c] += eps
            with torch.no_grad():
                numeric = (f(bumped).sum() - out.sum()) / eps
            assert float(grid.grad[row, c]) == pytest.approx(float(numeric), abs=2e-3)


def _field(res=(24, 20, 16), offset=0.0, scale=1.0, seed=0, step_voxels=0.5):
    g = torch.Generator().manual_seed(seed)
    aabb = torch.tensor([[-1.0, -0.8, -0.6], [1.0, 0.8, 0.6]]) * scale + offset
    f = GridField(aabb, res, sh_degree=1, step_voxels=step_voxels)
    with torch.no_grad():
        f.density.copy_(torch.randn(f.density.shape, generator=g) * 3)
        f.colour.copy_(torch.randn(f.colour.shape, generator=g))
    return f


def _rays(n, offset=0.0, scale=1.0, seed=1):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g) * 0.2 * scale + torch.tensor([0.0, 0.0, -3.0]) * scale + offset
    target = (torch.rand(n, 3, generator=g) - 0.5) * 1.6 * scale + offset
    d = target - o
    d = d / d.norm(dim=-1, keepdim=True)
    near, far = torch.full((n,), 0.1 * scale), torch.full((n,), 10.0 * scale)
    return o, d, near, far


@pytest.mark.parametrize("case", ["random", "huge", "zero", "miss", "far-from-origin"])
def test_a_render_and_its_gradients_match_the_reference(case):
    offset, scale = (1e4, 1.0) if case == "far-from-origin" else (0.0, 1.0)
    field0 = _field(offset=offset, scale=scale)
    with torch.no_grad():
        if case == "huge":
            field0.density.fill_(60.0)
        elif case == "zero":
            field0.density.fill_(-60.0)
    o, d, near, far = _rays(512, offset=offset, scale=scale)
    if case == "miss":
        d = -d  # every ray points away from the box
    bg = torch.tensor([0.2, 0.4, 0.6])

    def run():
        f = _field(offset=offset, scale=scale)
        f.load_state_dict(field0.state_dict())
        out = render_grid(f, o, d, near, far, bg, want_depth=True)
        loss = (out["rgb"] ** 2).sum() + out["opacity"].sum()
        loss.backward()
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in (f.density, f.colour)]
        return out["rgb"].detach(), out["opacity"].detach(), out["depth_median"].detach(), grads

    (rgb, op, dm, grads), (rgb_r, op_r, dm_r, grads_r) = _both(run)
    assert torch.isfinite(rgb).all() and torch.isfinite(grads[0]).all()
    _close(rgb, rgb_r)
    _close(op, op_r)
    _close(dm, dm_r, tol=1e-4 * (1e4 if case == "far-from-origin" else 1.0))
    for a, b in zip(grads, grads_r):
        _close(a, b, tol=1e-4)
    if case == "miss":
        assert torch.allclose(rgb, bg.expand_as(rgb)) and float(op.abs().max()) == 0.0


def test_row_adam_matches_the_reference_and_refuses_a_non_finite_row():
    def run(steps=5, poison=False):
        a = torch.nn.Parameter(torch.randn(500, 1, generator=torch.Generator().manual_seed(0)))
        b = torch.nn.Parameter(torch.randn(500, 9, generator=torch.Generator().manual_seed(1)))
        opt = RowAdam([a, b], [0.1, 0.05], bounds=[(-0.5, 0.5), None])
        ok = True
        for step in range(steps):
            rows = torch.randint(0, 500, (64, 8), generator=torch.Generator().manual_seed(step))
            a.grad = torch.randn(500, 1, generator=torch.Generator().manual_seed(10 + step))
            b.grad = torch.randn(500, 9, generator=torch.Generator().manual_seed(20 + step))
            if poison and step == steps - 1:
                b.grad[int(rows[3, 2])] = math.nan  # a touched row of the second grid
            ok = opt.step([[rows], [rows[:32]]])
        return a.detach().clone(), b.detach().clone(), opt.m[1].clone(), ok

    (a, b, m, ok), (a_r, b_r, m_r, ok_r) = _both(run)
    assert ok and ok_r
    _close(a, a_r, 1e-6)
    _close(b, b_r, 1e-6)
    _close(m, m_r, 1e-6)
    # a non-finite touched gradient: the step is refused and neither grid moves
    (pa, pb, _, pok), (_, _, _, pok_r) = _both(lambda: run(poison=True))
    four = run(steps=4)
    assert not pok and not pok_r
    assert torch.equal(pa, four[0]) and torch.equal(pb, four[1])


@pytest.mark.parametrize("channels", [1, 3])
def test_row_adam_moves_the_marked_rows_only(channels):
    """The compiled Adam on a grid where a step marks few rows (whole 64-row tiles unmarked, marked runs
    of one row and of many): marked rows as Adam's formula gives them, clamped to the bounds, their
    gradient cleared; every other row, its moments and its gradient, bit for bit as it was (values
    outside the bounds included: a row no step moved is not clamped)."""
    k = kernels.load()
    g = torch.Generator().manual_seed(5)
    n = 1000
    p, grad = torch.randn(n, channels, generator=g), torch.randn(n, channels, generator=g)
    m, v = torch.randn(n, channels, generator=g) * 0.1, torch.rand(n, channels, generator=g)
    mark = torch.zeros(n, dtype=torch.bool)
    mark[torch.randint(0, 300, (20,), generator=g)] = True  # scattered single rows
    mark[640:700] = True  # one long run across a tile boundary; rows 300-639 and 700+ stay unmarked
    before = [t.clone() for t in (p, grad, m, v)]
    lr, b1, b2, c1, c2, eps = 0.05, 0.9, 0.99, 0.3, 0.2, 1e-8
    lo, hi = -1.0, 1.5  # about a quarter of the values fall outside
    k.row_adam_update(p, grad, m, v, mark, lr, b1, b2, c1, c2, eps, True, lo, hi)
    p0, g0, m0, v0 = before
    m_ref = m0 * b1 + (1 - b1) * g0
    v_ref = v0 * b2 + (1 - b2) * g0 * g0
    p_ref = (p0 - lr * (m_ref / c1) / ((v_ref / c2).sqrt() + eps)).clamp(lo, hi)
    assert float(((p_ref[mark] == lo) | (p_ref[mark] == hi)).float().mean()) > 0.1
    on = mark
    _close(m[on], m_ref[on], 1e-6)
    _close(v[on], v_ref[on], 1e-6)
    _close(p[on], p_ref[on], 1e-6)
    assert torch.equal(grad[on], torch.zeros_like(grad[on]))
    off = ~mark
    for now, was in ((p, p0), (grad, g0), (m, m0), (v, v0)):
        assert torch.equal(now[off], was[off])


@pytest.mark.parametrize("tv", [0.0, 0.1])
def test_training_steps_through_the_gradient_buffers_match_the_reference(tv):
    """Three optimiser steps on a render loss (and a total-variation term, whose gradient arrives
    densely beside the kernels' buffer): the same grids as the pure-torch path."""
    from stages.nerf.grid import total_variation

    field0 = _field(seed=4)
    o, d, near, far = _rays(256, seed=5)
    target = torch.rand(256, 3, generator=torch.Generator().manual_seed(6))
    bg = torch.tensor([1.0, 1.0, 1.0])

    def run():
        f = _field(seed=4)
        f.load_state_dict(field0.state_dict())
        opt = RowAdam([f.density, f.colour], [0.1, 0.1])
        for step in range(3):
            touched = ([], [])
            f.touched = touched
            out = render_grid(f, o, d, near, far, bg)
            loss = ((out["rgb"] - target) ** 2).mean()
            if tv:
                ids = torch.randint(0, f.density.shape[0], (500,), generator=torch.Generator().manual_seed(step))
                loss = loss + tv * total_variation(f.density, f.res, ids)
                strides = torch.tensor([f.res[1] * f.res[2], f.res[2], 1])
                near_ids = (ids[:, None] + strides[None]).clamp(max=f.density.shape[0] - 1)
                for lst in touched:
                    lst.extend([ids, near_ids])
            opt.zero_grad()
            loss.backward()
            f.touched = None
            assert opt.step(list(touched))
        return f.density.detach().clone(), f.colour.detach().clone()

    (dens, col), (dens_r, col_r) = _both(run)
    _close(dens, dens_r, 1e-4)
    _close(col, col_r, 1e-4)


def _sparse_occupancy(cells, seed=2):
    """Per 8^3 block of cells (the march's jump unit): empty, full, or a random third of its cells."""
    g = torch.Generator().manual_seed(seed)
    occ = torch.zeros(cells, dtype=torch.bool)
    for bx in range(0, cells[0], 8):
        for by in range(0, cells[1], 8):
            for bz in range(0, cells[2], 8):
                kind = int(torch.randint(0, 3, (1,), generator=g))
                view = occ[bx:bx + 8, by:by + 8, bz:bz + 8]
                view[...] = True if kind == 1 else (torch.rand(view.shape, generator=g) < 0.3 if kind == 2 else False)
    return occ


def _rays_everywhere(n, seed=3):
    """Rays from inside and outside the box in every direction, a quarter of them along an axis or in
    an axis plane (a direction component exactly zero)."""
    g = torch.Generator().manual_seed(seed)
    o = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([3.0, 2.4, 1.8])
    d = torch.randn(n, 3, generator=g)
    q = n // 4
    d[:q // 2] = torch.eye(3).repeat(q, 1)[:q // 2] * torch.sign(torch.randn(q // 2, 1, generator=g))
    d[q // 2:q, torch.randint(0, 3, (1,), generator=g)] = 0.0
    d = d / d.norm(dim=-1, keepdim=True)
    return o, d, torch.zeros(n), torch.full((n,), 10.0)


def _render_case(case):
    offset = 1e4 if case == "far-from-origin" else 0.0
    # "step-0.7": a marching step that is not half a voxel (the kernel's general opacity path)
    field = _field(res=(42, 35, 27) if case == "sparse" else (24, 20, 16), offset=offset,
                   step_voxels=0.7 if case == "step-0.7" else 0.5)
    with torch.no_grad():
        if case == "huge":
            field.density.fill_(60.0)
        elif case == "zero":
            field.density.fill_(-60.0)
        elif case == "sparse":
            field.occupancy.copy_(_sparse_occupancy(tuple(field.occupancy.shape)))
    o, d, near, far = _rays_everywhere(2048) if case == "sparse" else _rays(512, offset=offset)
    if case == "miss":
        d = -d
    return field, (o, d, near, far, torch.tensor([0.2, 0.4, 0.6]))


@pytest.mark.parametrize("case", ["random", "huge", "zero", "miss", "far-from-origin", "sparse", "step-0.7"])
def test_the_fused_march_and_composite_matches_the_reference(case):
    """The whole render in one kernel (render_ops.cpp) against render_grid's torch code: colour, opacity
    and both depths, and the gradients of a loss on colour and opacity into both grids."""
    from stages.nerf.field import fused_render_applies, render_grid_fused

    field0, rays = _render_case(case)
    assert fused_render_applies(field0, rays[0])

    def fused():
        f = _field(res=field0.res, step_voxels=field0.step_voxels)  # the state carries the box and occupancy
        f.load_state_dict(field0.state_dict())
        out = render_grid_fused(f, *rays, terminate=False)
        ((out["rgb"] ** 2).sum() + out["opacity"].sum()).backward()
        with torch.no_grad():
            depth = render_grid_fused(f, *rays, terminate=False)
        return out, depth, [p.grad if p.grad is not None else torch.zeros_like(p) for p in (f.density, f.colour)]

    def reference():
        f = _field(res=field0.res, step_voxels=field0.step_voxels)  # the state carries the box and occupancy
        f.load_state_dict(field0.state_dict())
        with kernels.pure_torch():
            out = render_grid(f, *rays, want_depth=True)
            ((out["rgb"] ** 2).sum() + out["opacity"].sum()).backward()
        return out, [p.grad if p.grad is not None else torch.zeros_like(p) for p in (f.density, f.colour)]

    out, depth, grads = fused()
    ref, grads_r = reference()
    assert out["samples"] == ref["samples"]
    _close(out["rgb"].detach(), ref["rgb"].detach())
    _close(out["opacity"].detach(), ref["opacity"].detach())
    _close(depth["depth_expected"], ref["depth_expected"].detach(), tol=1e-5)
    _close(depth["depth_median"], ref["depth_median"].detach(), tol=1e-4)  # a log of a ratio near 1
    for a, b in zip(grads, grads_r):
        _close(a, b, tol=1e-4)
    if case == "huge":
        assert float(grads[0].abs().max()) > 0  # the first sample of each ray still learns


@pytest.mark.parametrize("case", ["random", "huge", "zero", "miss", "far-from-origin", "sparse", "step-0.7"])
def test_the_fused_distortion_loss_and_its_gradient_match_the_reference(case):
    """render_ops' distortion (summed in the march, its gradient through the same closed form as the
    colour's) against render.distortion_loss on the torch path, with a loss on colour beside it."""
    from stages.nerf.field import render_grid_fused

    field0, rays = _render_case(case)
    # a field that puts weight on several separated runs along a ray, so the pairwise term is not small
    if case == "random":
        with torch.no_grad():
            field0.density.mul_(3.0)

    def loss_of(out):
        return (out["rgb"] ** 2).sum() + 0.7 * out["distortion"].sum()

    def fused():
        f = _field(res=field0.res, step_voxels=field0.step_voxels)
        f.load_state_dict(field0.state_dict())
        out = render_grid_fused(f, *rays, terminate=False)
        loss_of(out).backward()
        return out["distortion"].detach(), [p.grad if p.grad is not None else torch.zeros_like(p)
                                            for p in (f.density, f.colour)]

    def reference():
        f = _field(res=field0.res, step_voxels=field0.step_voxels)
        f.load_state_dict(field0.state_dict())
        with kernels.pure_torch():
            out = render_grid(f, *rays, want_distortion=True)
            loss_of(out).backward()
        return out["distortion"].detach(), [p.grad if p.grad is not None else torch.zeros_like(p)
                                            for p in (f.density, f.colour)]

    dist, grads = fused()
    dist_r, grads_r = reference()
    _close(dist, dist_r, tol=1e-5)
    for a, b in zip(grads, grads_r):
        _close(a, b, tol=1e-4)
    if case in ("random", "sparse", "step-0.7"):
        assert float(dist_r.max()) > 1e-3  # the case exercises the loss
    if case in ("zero", "miss"):
        assert float(dist.abs().max()) < 1e-6


@pytest.mark.parametrize("case", ["random", "huge"])
def test_early_termination_changes_the_render_by_less_than_its_threshold(case):
    from stages.nerf.field import render_grid_fused
    from stages.nerf.render import T_TERMINATE

    field, rays = _render_case(case)
    with torch.no_grad():
        full = render_grid_fused(field, *rays, terminate=False)
        cut = render_grid_fused(field, *rays, terminate=True)
    assert float((full["opacity"] - cut["opacity"]).abs().max()) <= T_TERMINATE
    assert float((full["rgb"] - cut["rgb"]).abs().max()) <= T_TERMINATE
    if case == "huge":  # every ray is opaque at its first sample
        assert cut["samples"] <= len(rays[0]) < full["samples"] / 10


def test_the_fused_gradient_is_the_same_on_one_thread_and_two():
    """The scatter is split by grid rows, not by rays: every row sums in sample order, so the thread
    count cannot change a bit of the gradient (the same field on a loaded or a quiet machine)."""
    from stages.nerf.field import render_grid_fused

    field0, rays = _render_case("random")
    threads = torch.get_num_threads()

    def grads(n):
        torch.set_num_threads(n)
        f = _field()
        f.load_state_dict(field0.state_dict())
        out = render_grid_fused(f, *rays)
        ((out["rgb"] - 0.5) ** 2).sum().backward()
        return f.density.grad.clone(), f.colour.grad.clone()

    try:
        one, two = grads(1), grads(2)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])


def test_a_non_finite_render_gradient_refuses_the_step():
    """The render kernel checks the rows it writes, and RowAdam trusts that check instead of scanning
    them again: a NaN that reaches a gradient must still stop the step, with neither grid moved."""
    field, rays = _render_case("random")
    opt = RowAdam([field.density, field.colour], [0.1, 0.1])

    def step(poison):
        touched = ([], [])
        field.touched = touched
        out = render_grid(field, *rays)
        loss = ((out["rgb"] - 0.5) ** 2).mean()
        if poison:
            loss = loss + out["opacity"][7] * math.nan  # one ray's gradient is NaN
        opt.zero_grad()
        loss.backward()
        field.touched = None
        assert all(getattr(t[0], "finite", None) is not None for t in touched)  # the kernel's own masks
        return opt.step(list(touched))

    assert step(False)
    before = field.density.detach().clone(), field.colour.detach().clone()
    assert not step(True)
    assert torch.equal(field.density.detach(), before[0]) and torch.equal(field.colour.detach(), before[1])
    assert step(False)  # and the buffers were cleared: the next step is clean


@pytest.mark.parametrize("channels", [1, 3, 4, 27])
def test_total_variation_on_the_rows_a_step_read_matches_its_definition_and_the_kernel(channels):
    """tv_gradient_rows is the float64 autograd gradient of weight / (2M) * sum_v sum_n |g_v - g_n|^2
    over the marked rows v with their neighbours n held; the kernel gives the same on float32 (edge
    and corner rows included), leaves unmarked rows alone, and the same bits on 1 or 2 threads (for the
    grid's usual channel counts, which the kernel unrolls, and for another)."""
    from stages.nerf.grid import tv_gradient_rows

    gen = torch.Generator().manual_seed(11)
    res = (6, 5, 7)
    n = math.prod(res)
    grid = torch.randn(n, channels, generator=gen, dtype=torch.float64)
    mark = torch.rand(n, generator=gen) < 0.35
    mark[[0, n - 1]] = True  # two corners
    rows = mark.nonzero().squeeze(1)
    weight = 0.7
    leaf = grid.clone().requires_grad_(True)
    strides = (res[1] * res[2], res[2], 1)
    ijk = torch.stack([rows // strides[0], (rows // strides[1]) % res[1], rows % res[2]], 1)
    loss = leaf.new_zeros(())
    for d in range(3):
        for sign, ok in ((1, ijk[:, d] < res[d] - 1), (-1, ijk[:, d] > 0)):
            loss = loss + ((leaf[rows[ok]] - grid[rows[ok] + sign * strides[d]]) ** 2).sum()
    (weight / (2 * len(rows)) * loss).backward()
    ref = tv_gradient_rows(grid, res, rows, weight)
    torch.testing.assert_close(ref, leaf.grad[rows], rtol=1e-12, atol=1e-12)
    k = kernels.load()
    outs = []
    for threads in (1, 2):
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            buf = torch.full((n, channels), 0.25)
            assert k.tv_add_rows(grid.float(), buf, mark, list(res), weight) == len(rows)
        finally:
            torch.set_num_threads(before)
        outs.append(buf)
    assert torch.equal(outs[0], outs[1])
    _close(outs[0][rows] - 0.25, ref.float(), 1e-5)
    assert torch.equal(outs[0][~mark], torch.full((int((~mark).sum()), channels), 0.25))


def test_mismatched_buffers_are_refused_not_read_past():
    """A shape mismatch that the kernels would otherwise read or write past (an Adam state sized for
    another grid, a row mask too short, near/far for fewer rays, an SH degree the per-sample buffers do
    not hold, a grid with one vertex on an axis, a distortion gradient for fewer rays) raises instead of corrupting memory."""
    k = kernels.load()
    p, g = torch.zeros(64, 4), torch.zeros(64, 4)
    good = dict(m=torch.zeros(64, 4), v=torch.zeros(64, 4), mark=torch.ones(64, dtype=torch.bool))
    k.row_adam_update(p, g, good["m"], good["v"], good["mark"], 0.1, 0.9, 0.99, 1.0, 1.0, 1e-8, True, -math.inf, math.inf)
    for bad in (dict(good, m=torch.zeros(32, 4)), dict(good, v=torch.zeros(64, 3)),
                dict(good, mark=torch.ones(10, dtype=torch.bool))):
        with pytest.raises(RuntimeError):
            k.row_adam_update(p, g, bad["m"], bad["v"], bad["mark"], 0.1, 0.9, 0.99, 1.0, 1.0, 1e-8, True, -math.inf, math.inf)
    with pytest.raises(RuntimeError):
        k.trilinear_forward(torch.zeros(4, 1), torch.zeros(3, 3), 1, 2, 2)
    with pytest.raises(RuntimeError):
        k.trilinear_backward_grid_into(torch.zeros(8, 1), torch.zeros(2, 1), torch.zeros(3, 3), 2, 2, 2)

    field, (o, d, near, far, _) = _render_case("random")
    args = [field.density.detach(), field.colour.detach(), field.occupancy.contiguous(), torch.zeros(0, dtype=torch.uint8)]
    rest = [[float(v) for v in field.aabb.reshape(-1).tolist()], list(field.res), field.shift, field.voxel_size,
            field.step]
    tail = [1e-4, 1e-4, False, 4096, True]
    out = k.render_forward(*args, o, d, near, far, o.new_zeros(0), *rest, field.sh_degree, *tail)
    assert int(out[7].sum()) == len(out[8]) > 0  # every slot the count pass made room for is used
    R = len(o)
    grads = [torch.zeros(R, 3), torch.zeros(R)]
    buffers = [list(field.res), field.voxel_size, field.step, field.sh_degree, torch.zeros(len(field.density), 1),
               torch.zeros(len(field.colour), field.colour.shape[1]), torch.zeros(len(field.density), dtype=torch.bool),
               torch.zeros(len(field.colour), dtype=torch.bool)]
    k.render_backward(*grads, torch.ones(R), d, *out[6:], *buffers)
    with pytest.raises(RuntimeError):  # a distortion gradient for fewer rays
        k.render_backward(*grads, torch.ones(R - 1), d, *out[6:], *buffers)
    with pytest.raises(RuntimeError):
        k.render_forward(*args, o, d, near[:-1], far, o.new_zeros(0), *rest, field.sh_degree, *tail)
    with pytest.raises(RuntimeError):
        k.render_forward(*args, o, d, near, far, o.new_zeros(0), *rest, 3, *tail)
    with pytest.raises(RuntimeError):  # a coarse occupancy of another grid's shape
        k.render_forward(*args[:3], torch.zeros(1, 1, 1, dtype=torch.uint8), o, d, near, far, o.new_zeros(0), *rest,
                         field.sh_degree, *tail)


def test_the_coarse_occupancy_is_rebuilt_when_the_occupancy_changes():
    """The trainer's renders reuse one coarse occupancy per grid; a grid changed in place (or replaced)
    must render as a field that never saw the old one."""
    def fresh(occ):
        f, rays = _render_case("random")
        f.occupancy = occ.clone()
        return f, rays

    field, (o, d, near, far, bg) = _render_case("random")
    render_grid(field, o, d, near, far, bg)  # builds and keeps the coarse occupancy of the full grid
    sparse = _sparse_occupancy(field.occupancy.shape)
    field.occupancy.copy_(sparse)  # in place: the same tensor object, a new version
    ref_field, _ = fresh(sparse)
    assert torch.equal(render_grid(field, o, d, near, far, bg)["rgb"], render_grid(ref_field, o, d, near, far, bg)["rgb"])
    field.occupancy = torch.zeros_like(sparse)  # replaced, as update_occupancy does
    assert float(render_grid(field, o, d, near, far, bg)["opacity"].detach().abs().max()) == 0.0


def test_a_build_lock_left_by_an_interrupted_build_is_cleared_and_a_live_one_kept(tmp_path):
    """torch's extension builder waits for ever while its lock file exists: one that a killed build
    left (older than any build takes) must go, one that a running build holds must stay."""
    import os
    import time

    lock = tmp_path / "lock"
    lock.touch()
    kernels._clear_stale_lock(tmp_path)
    assert lock.exists()  # a build may be running now
    old = time.time() - kernels.STALE_LOCK_S - 60
    os.utime(lock, (old, old))
    kernels._clear_stale_lock(tmp_path)
    assert not lock.exists()
    kernels._clear_stale_lock(tmp_path)  # nothing there: nothing to do


@pytest.mark.slow
@pytest.mark.skipif(not kernels.isa_flags(), reason="this CPU gets the baseline build only (no AVX2)")
def test_the_avx2_build_trains_the_same_bits_as_the_baseline_build(tmp_path):
    """Three training steps (render, backward, Adam with a clamp, on a sparse occupancy and with SH
    degree 1 and degree 0 colour) through the AVX2 build and through a build without it: bit for bit the
    same grids, so the instruction set a user's CPU has cannot change their mesh."""
    from torch.utils import cpp_extension

    baseline = cpp_extension.load(
        name="pipeline_grid_ops_baseline_test", sources=[str(p) for p in kernels.SOURCES],
        extra_include_paths=[str(kernels.SOURCES[0].parent)], build_directory=str(tmp_path),
        extra_cflags=["-O3", "-fno-math-errno", "-fopenmp"], extra_ldflags=["-fopenmp"])
    o, d, near, far = _rays_everywhere(2048)
    target = torch.rand(2048, 3, generator=torch.Generator().manual_seed(6))

    def run(degree):
        f = _field(res=(42, 35, 27), seed=4)
        if degree == 0:
            f = GridField(f.aabb, f.res, sh_degree=0)
            with torch.no_grad():
                f.density.copy_(torch.randn(f.density.shape, generator=torch.Generator().manual_seed(4)) * 3)
        f.occupancy.copy_(_sparse_occupancy(f.occupancy.shape))
        opt = RowAdam([f.density, f.colour], [0.1, 0.1], bounds=[(-2.0, 2.0), None])
        for _ in range(3):
            touched = ([], [])
            f.touched = touched
            out = render_grid(f, o, d, near, far, torch.ones(3))
            loss = ((out["rgb"] - target) ** 2).mean() + 0.1 * out["opacity"].mean()
            opt.zero_grad()
            loss.backward()
            f.touched = None
            assert opt.step(list(touched))
        return f.density.detach().clone(), f.colour.detach().clone()

    avx2 = kernels.load()
    for degree in (1, 0):
        ours = run(degree)
        kernels._state["module"] = baseline
        try:
            base = run(degree)
        finally:
            kernels._state["module"] = avx2
        assert torch.equal(ours[0], base[0]) and torch.equal(ours[1], base[1])


def test_the_instruction_set_follows_the_cpu_and_can_be_turned_off(monkeypatch):
    """AVX2 only where torch finds it on an x86-64 CPU, never with fused multiply-add (it would round
    differently from the torch path), and PIPELINE_KERNELS_ISA=baseline turns it off."""
    import platform

    flags = kernels.isa_flags()
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    has_avx2 = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")
    assert (flags == ["-mavx2", "-ffp-contract=off"]) == (x86 and has_avx2)
    assert not any("fma" in f or f.startswith("-march") for f in flags)
    monkeypatch.setenv("PIPELINE_KERNELS_ISA", "baseline")
    assert kernels.isa_flags() == []
