"""The fast field's building blocks: trilinear grid reads, SH basis, occupancy bound, 2-D encoding fits."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vision.image_metrics import psnr, ssim
from stages.nerf.field import GridField, march, render_grid
from stages.nerf.grid import trilinear, upsample
from stages.nerf.sh import sh_basis
from stages.nerf.vanilla import positional_encoding, sample_pdf


def test_trilinear_reproduces_linear_functions_and_corners():
    res = (4, 5, 6)
    ijk = torch.stack(torch.meshgrid(*[torch.arange(r, dtype=torch.float64) for r in res], indexing="ij"), -1)
    lin = (1.5 * ijk[..., 0] - 2.0 * ijk[..., 1] + 0.25 * ijk[..., 2] + 3.0).reshape(-1, 1)
    x = torch.rand(200, 3, dtype=torch.float64) * torch.tensor([3.0, 4.0, 5.0], dtype=torch.float64)
    got = trilinear(lin, res, x)[:, 0]
    want = 1.5 * x[:, 0] - 2.0 * x[:, 1] + 0.25 * x[:, 2] + 3.0
    assert torch.allclose(got, want, atol=1e-12)
    # exactly at a vertex, the vertex value; beyond the grid, the clamped boundary value
    v = torch.randn(math.prod(res), 2, dtype=torch.float64)
    assert torch.allclose(trilinear(v, res, torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)),
                          v[(1 * 5 + 2) * 6 + 3][None])
    far = torch.tensor([[10.0, -3.0, 5.0]], dtype=torch.float64)
    assert torch.allclose(trilinear(v, res, far), v[(3 * 5 + 0) * 6 + 5][None])


def test_trilinear_gradcheck_grid_and_points():
    g = torch.randn(3 * 4 * 5, 2, dtype=torch.float64, requires_grad=True)
    # keep points off the cell faces, where the derivative in x jumps
    x = (torch.rand(9, 3, dtype=torch.float64) * 0.8 + 0.1 + torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda g, x: trilinear(g, (3, 4, 5), x), (g, x))


def test_upsample_keeps_a_linear_field():
    res, new = (5, 5, 5), (9, 7, 11)
    ijk = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, r) for r in res], indexing="ij"), -1).reshape(-1, 3)
    up = upsample((ijk @ torch.tensor([1.0, 2.0, -1.0]))[:, None], res, new)
    ijk2 = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, r) for r in new], indexing="ij"), -1).reshape(-1, 3)
    assert torch.allclose(up[:, 0], ijk2 @ torch.tensor([1.0, 2.0, -1.0]), atol=1e-5)


def test_sh_basis_is_orthonormal_on_the_sphere():
    d = torch.randn(400000, 3, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    B = sh_basis(d, 2)
    gram = (B.T @ B) * (4 * math.pi / len(d))
    assert torch.allclose(gram, torch.eye(9, dtype=torch.float64), atol=0.02)


def test_cell_max_alpha_bounds_every_sample_in_the_cell():
    torch.manual_seed(0)
    f = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), (6, 6, 6))
    with torch.no_grad():
        f.density.normal_(0, 3)
    amax = f.cell_max_alpha()
    x = torch.rand(20000, 3) * 2 - 1
    alpha = -torch.expm1(-f.sigma(x) * f.step)
    c = ((x + 1) / 2 * 5).floor().long().clamp(0, 4)
    bound = amax[c[:, 0], c[:, 1], c[:, 2]]
    assert bool((alpha <= bound * (1 + 1e-5) + 1e-7).all())
    # the occupancy test on the raw density is the same as thresholding that alpha
    exact = torch.nn.functional.max_pool3d(f.density.detach().view(1, 1, 6, 6, 6), 2, stride=1)[0, 0]
    assert torch.equal(f.cell_max_raw(), exact)
    for a in (1e-3, 0.05, 0.5):
        assert torch.equal(f.cells_above(a), amax > a), a


def test_grid_render_of_a_filled_cube_matches_the_closed_form():
    """Density constant inside the box: opacity 1 - exp(-sigma L) with L the chord through the box."""
    f = GridField(torch.tensor([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]), (9, 9, 9))
    target_sigma = 3.0
    with torch.no_grad():
        raw = math.log(math.expm1(target_sigma * f.voxel_size)) - f.shift
        f.density.fill_(raw)
    assert abs(float(f.sigma(torch.zeros(1, 3)).detach()) - target_sigma) < 1e-4
    o = torch.tensor([[-2.0, 0.1, 0.05], [-2.0, 0.7, 0.0], [0.0, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = render_grid(f.eval(), o, d, torch.zeros(3), torch.full((3,), 10.0), torch.ones(3), want_depth=True)
    # ray 0 crosses 1.0, ray 1 misses, ray 2 starts inside (0.5 to go); the step quantises L
    for r, L in ((0, 1.0), (1, 0.0), (2, 0.5)):
        assert abs(float(out["opacity"][r].detach()) - (1 - math.exp(-target_sigma * L))) < 0.02
    assert out["rgb"][1].tolist() == [1.0, 1.0, 1.0]


def test_march_skips_empty_cells_and_rays_that_miss():
    f = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), (9, 9, 9))
    f.occupancy[:] = False
    f.occupancy[4, 4, 4] = True  # one cell at the centre, 0.25 wide
    o = torch.tensor([[-3.0, 0.1, 0.1], [-3.0, 2.0, 0.0], [-3.0, 0.9, 0.9]])
    d = torch.tensor([[1.0, 0.0, 0.0]] * 3)
    ray_ids, t, pos, K = march(f, o, d, torch.zeros(3), torch.full((3,), 10.0))
    assert set(ray_ids.tolist()) == {0}
    x = o[0, 0] + t
    assert bool(((x >= 0.0) & (x <= 0.25)).all()) and len(t) == 2  # 0.25 / (0.5 voxel) = 2 samples


def test_masks_carve_cells_outside_every_silhouette():
    from stages.nerf.capacity import Visibility

    f = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), (17, 17, 17))
    K = [[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]
    c2w = np.eye(4)
    c2w[2, 3] = -4.0  # looking down +z at the box
    mask = np.zeros((100, 100), np.uint8)
    mask[40:60, 40:60] = 255  # a square of half-width 10 px = 0.4 units at distance 4
    vis = Visibility([{"c2w": c2w.tolist(), "K": K, "width": 100, "height": 100, "near_far": [3.0, 5.0]}],
                     [mask], torch.device("cpu"))
    keep, info = vis.cells(f)
    centres = f.cell_centres().view(16, 16, 16, 3)
    lateral = centres[..., :2].abs().amax(-1)
    assert bool(keep[lateral < 0.35].all())  # inside the silhouette cone: kept
    assert not bool(keep[lateral > 0.7].any())  # well outside: carved
    assert info["outside_masks"] > 0


def _image(h=64, w=64):
    y, x = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    img = torch.stack([0.5 + 0.5 * torch.sin(18 * x) * torch.cos(11 * y),
                       ((x * 6).floor() + (y * 6).floor()) % 2, 0.5 + 0.4 * torch.sin(25 * x * y)], -1)
    return img.clamp(0, 1)


def _fit(model, inputs, target, steps=400, lr=1e-2):
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        loss = ((model(inputs) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return psnr(model(inputs).clamp(0, 1), target)


def test_2d_image_fit_encodings_beat_raw_coordinates():
    """The lecture's 2-D case: raw (x, y) into an MLP blurs the image; Fourier features and our
    grid read both fit it."""
    torch.manual_seed(0)
    img = _image()
    h, w, _ = img.shape
    y, x = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    xy = torch.stack([x, y], -1).reshape(-1, 2)
    target = img.reshape(-1, 3)

    def mlp(d_in):
        return torch.nn.Sequential(torch.nn.Linear(d_in, 128), torch.nn.ReLU(), torch.nn.Linear(128, 128),
                                   torch.nn.ReLU(), torch.nn.Linear(128, 3), torch.nn.Sigmoid())

    raw = _fit(mlp(2), xy, target)
    pe_net = mlp(2 + 2 * 2 * 6)
    pe = _fit(pe_net, positional_encoding(xy, 6), target)

    class Grid2D(torch.nn.Module):  # our trilinear read with a single z layer pair
        def __init__(self):
            super().__init__()
            self.g = torch.nn.Parameter(torch.zeros(h * w * 2, 3))

        def forward(self, xy):
            ij = (xy.flip(-1) + 1) / 2 * torch.tensor([h - 1.0, w - 1.0])
            return torch.sigmoid(trilinear(self.g, (h, w, 2), torch.cat([ij, torch.zeros(len(ij), 1)], 1)))

    grid = _fit(Grid2D(), xy, target, lr=0.1)
    print(f"2-D fit PSNR: raw {raw:.2f} dB, Fourier {pe:.2f} dB, grid {grid:.2f} dB")
    assert pe > raw + 15.0, (raw, pe)
    assert grid > raw + 15.0, (raw, grid)


def test_sample_pdf_follows_the_weights():
    edges = torch.linspace(0, 1, 11)[None]
    w = torch.zeros(1, 10)
    w[0, 7] = 1.0
    s = sample_pdf(edges, w, 64)
    assert float(((s >= 0.7) & (s <= 0.8)).float().mean()) > 0.95


def test_metrics_known_answers():
    a = torch.rand(32, 32, 3, generator=torch.Generator().manual_seed(0))
    assert psnr(a, a) == math.inf and abs(ssim(a, a) - 1) < 1e-12
    assert abs(psnr(torch.zeros(4, 4, 3, dtype=torch.float64), torch.full((4, 4, 3), 0.1, dtype=torch.float64)) - 20.0) < 1e-9
    assert ssim(a, 1 - a) < 0.0


def test_environment_map_gives_each_direction_its_own_background():
    """A field with an environment map composites the map's colour in the ray's direction behind it,
    whatever constant background is passed; two directions far apart get independent colours."""
    f = GridField(torch.tensor([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]), (5, 5, 5), env_res=(8, 16))
    with torch.no_grad():
        f.density.fill_(-30.0)  # empty box: the background is all a ray sees
        f.env.zero_()
        # longitude 0 (+x) red, longitude pi/2 (+y) blue
        f.env[0, :, 7:9] = 5.0
        f.env[2, :, 11:13] = 5.0
    o = torch.zeros(2, 3)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    out = render_grid(f.eval(), o, d, torch.zeros(2), torch.full((2,), 10.0), torch.zeros(3))
    red, blue = out["rgb"].detach()
    assert red[0] > 0.95 and red[2] < 0.6 and blue[2] > 0.95 and blue[0] < 0.6
    spec = f.spec()
    g = GridField.from_spec(spec)
    g.load_state_dict(f.state_dict())
    assert torch.allclose(g.background_rgb(d), f.background_rgb(d))


def test_depth_loss_is_zero_for_an_opaque_layer_at_the_target_and_pulls_towards_it():
    """sum_i w_i (t_i - t*)^2 / sigma^2 + (1 - opacity)^2: small for a thin opaque layer at t*, large for
    one elsewhere or for a transparent field; its gradient raises density near t* and lowers it away."""
    box = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    f = GridField(box, (41, 41, 41), step_voxels=0.5)
    x = torch.linspace(-1, 1, 41)
    o = torch.tensor([[-3.0, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0]])

    def loss_for(layer_x, target_t):
        with torch.no_grad():
            raw = torch.where((x - layer_x).abs() < 0.06, 40.0, -40.0)
            f.density.copy_(raw[:, None, None].expand(41, 41, 41).reshape(-1, 1))
        out = render_grid(f, o, d, torch.zeros(1), torch.full((1,), 10.0), torch.ones(3),
                          depth_target=torch.tensor([target_t]), depth_sigma=0.2)
        return out["depth_loss"][0]

    at = float(loss_for(0.0, 3.0).detach())  # layer at x = 0, i.e. t = 3
    away = float(loss_for(0.5, 3.0).detach())  # layer at t = 3.5: 2.5 sigma off
    assert at < 0.2 and away > 10 * max(at, 0.1)
    with torch.no_grad():
        f.density.fill_(-40.0)
    empty = render_grid(f, o, d, torch.zeros(1), torch.full((1,), 10.0), torch.ones(3),
                        depth_target=torch.tensor([3.0]), depth_sigma=0.1)["depth_loss"][0]
    assert float(empty.detach()) == pytest.approx(1.0, abs=1e-3)  # nothing opaque: the (1 - opacity)^2 term
    # from a half-transparent field, descending the loss raises density at the target, not far from it
    with torch.no_grad():
        f.density.fill_(0.0)
    f.density.grad = None
    render_grid(f, o, d, torch.zeros(1), torch.full((1,), 10.0), torch.ones(3),
                depth_target=torch.tensor([3.0]), depth_sigma=0.1)["depth_loss"][0].backward()
    g = f.density.grad.view(41, 41, 41)[:, 20, 20]
    assert g[20] < 0 and g[20] < g[35]  # x = 0 (t = 3) wants more density; x = 0.75 (behind) less so


def _sphere_rays(n_cams=6, size=48, radius=0.5, distance=3.0):
    """Rays of ``n_cams`` cameras on a ring looking at a sphere of ``radius`` at the origin, with each
    ray's distance to the sphere (inf where it misses)."""
    o_all, d_all = [], []
    for k in range(n_cams):
        a = 2 * math.pi * k / n_cams
        c = torch.tensor([distance * math.cos(a), distance * math.sin(a), 0.3])
        fwd = -c / c.norm()
        right = torch.linalg.cross(fwd, torch.tensor([0.0, 0.0, 1.0]))
        right = right / right.norm()
        up = torch.linalg.cross(right, fwd)
        u = (torch.arange(size) + 0.5) / size * 2 - 1
        uu, vv = torch.meshgrid(u, u, indexing="xy")
        d = fwd + 0.3 * (uu.reshape(-1, 1) * right + vv.reshape(-1, 1) * up)
        d_all.append(d / d.norm(dim=-1, keepdim=True))
        o_all.append(c.expand(size * size, 3))
    o, d = torch.cat(o_all), torch.cat(d_all)
    b = (o * d).sum(-1)
    disc = b ** 2 - ((o * o).sum(-1) - radius ** 2)
    t = torch.where(disc > 0, -b - torch.sqrt(disc.clamp_min(0)), torch.full_like(b, math.inf))
    return o, d, t


def test_a_field_seeded_from_depths_renders_them_before_any_step():
    """seed_density: the median depth rendered from a fresh grid seeded with a sphere's depths lies within
    a voxel of them (issue 37's test: under one voxel; measured: median 0.52 voxel in front, 98 % within
    2 voxels) and the seeded rays are opaque, where the fresh grid is fog."""
    from stages.nerf.seed import seed_density

    o, d, t = _sphere_rays()
    hit = torch.isfinite(t)
    field = GridField(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), (41, 41, 41))
    counts = seed_density(field, o[hit], d[hit], t[hit])
    assert counts["opaque_vertices"] > 0 and counts["clear_vertices"] > counts["opaque_vertices"]
    near, far = torch.full((len(o),), 0.5), torch.full((len(o),), 6.0)
    out = render_grid(field, o, d, near, far, torch.zeros(3), want_depth=True)
    err = (out["depth_median"][hit] - t[hit]).detach().abs() / field.voxel_size
    assert float(err.median()) < 1.0 and float((err < 2.0).float().mean()) > 0.95, float(err.median())
    assert float(out["opacity"][hit].detach().min()) > 0.95
    # an unseeded grid renders no such depth: the test would not pass on the fresh fog
    fresh = render_grid(GridField(field.aabb, field.res), o[hit], d[hit], near[hit], far[hit], torch.zeros(3),
                        want_depth=True)
    assert float(fresh["opacity"].detach().max()) < 0.9
