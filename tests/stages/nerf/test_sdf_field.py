"""The signed-distance grid (nerf.geometry=sdf): a sphere's distances render the sphere, survive a
re-grid, seed from depths, and the eikonal pull is the gradient of its term (float64) and zero on a plane."""
import math

import torch

from stages.nerf.field import GridField, SDFGridField, fused_render_applies, render_grid

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def _rays_at_the_sphere(n=7, radius=0.5):
    o = torch.zeros(n, 3)
    o[:, 0] = torch.linspace(-0.4, 0.4, n)
    o[:, 2] = -3.0
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3).contiguous()
    t_true = 3.0 - torch.sqrt(radius ** 2 - o[:, 0] ** 2)
    return o, d, t_true


def _render_depth(field, o, d):
    with torch.no_grad():
        out = render_grid(field, o, d, torch.zeros(len(o)), torch.full((len(o),), 10.0), torch.ones(3),
                          want_depth=True)
    return out


def test_a_sphere_of_distances_renders_the_sphere_and_survives_a_regrid():
    field = SDFGridField(BOX, (65, 65, 65), beta_voxels=1.0)  # the start: a sphere of half the half-size
    assert not fused_render_applies(field, torch.zeros(1, 3))  # the kernel knows softplus only
    o, d, t_true = _rays_at_the_sphere()
    out = _render_depth(field, o, d)
    assert float(out["opacity"].min()) > 0.999
    err = (out["depth_median"] - t_true).abs() / field.voxel_size
    # the median sits behind the level set by beta * ln(2)-ish (the optical depth is 1/2 at the surface)
    assert float(err.max()) < 0.7, err
    # a miss stays clear: a ray past the sphere's side
    miss = _render_depth(field, torch.tensor([[0.8, 0.0, -3.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert float(miss["opacity"][0]) < 1e-3
    # finer voxels over a smaller box: the distances are rescaled to the new voxels, so the surface stays
    field.resample(torch.tensor([[-0.8, -0.8, -0.8], [0.8, 0.8, 0.8]]), (97, 97, 97))
    out = _render_depth(field, o, d)
    assert float(((out["depth_median"] - t_true).abs() / field.voxel_size).max()) < 1.0
    # occupancy covers every cell the sphere's surface crosses, and not the far corners of the box
    occ = field.cells_above(1e-3)
    centres = field.cell_centres().reshape(*occ.shape, 3)
    r = centres.norm(dim=-1)
    near_surface = (r - 0.5).abs() < 0.5 * field.voxel_size
    assert bool(occ[near_surface].all()) and not bool(occ[r > 1.0].any())


def test_seeded_distances_render_the_depths_before_any_step():
    """Issue 37's "a field initialised from depths reproduces those depths before any training step"
    for the signed-distance grid: median error under one voxel on a sphere's depths."""
    from stages.nerf.seed import seed_density

    n = 40
    u = torch.linspace(-0.35, 0.35, n)
    X, Y = torch.meshgrid(u, u, indexing="ij")
    o = torch.stack([X.reshape(-1), Y.reshape(-1), torch.full((n * n,), -3.0)], 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(n * n, 3).contiguous()
    radius = 0.45
    hit = o[:, 0] ** 2 + o[:, 1] ** 2 < radius ** 2
    o, d = o[hit], d[hit]
    t = 3.0 - torch.sqrt(radius ** 2 - o[:, 0] ** 2 - o[:, 1] ** 2)
    field = SDFGridField(BOX, (41, 41, 41))
    with torch.no_grad():
        field.density.fill_(6.0)  # nothing anywhere: the seed alone must make the surface
    seed_density(field, o, d, t)
    out = _render_depth(field, o, d)
    err = (out["depth_median"] - t).abs() / field.voxel_size
    assert float(err.median()) < 1.0 and float(out["opacity"].min()) > 0.85, float(err.median())


def test_the_eikonal_pull_is_its_terms_gradient_and_zero_on_a_plane():
    field = SDFGridField(BOX, (9, 10, 11))
    pts = field.vertex_points()
    rows = torch.arange(0, field.density.shape[0], 3)
    with torch.no_grad():
        field.density.copy_(((pts[:, 0] - 0.1) / field.voxel_size)[:, None])  # a plane, in voxels
    grad, term = field.eikonal_rows(rows, 1.0)
    assert term < 1e-10 and float(grad.abs().max()) < 1e-6
    # a random grid: the pull on each row is d/ds_v of weight / M * sum_v (|g_v| - 1)^2, its neighbours held
    torch.manual_seed(0)
    values = torch.randn(field.density.shape[0], dtype=torch.float64)
    with torch.no_grad():
        field.density.copy_(values.float()[:, None])
    grad, _ = field.eikonal_rows(rows, 2.0)
    res, strides = field.res, (field.res[1] * field.res[2], field.res[2], 1)
    ijk = torch.stack([rows // strides[0], (rows // strides[1]) % res[1], rows % res[2]], 1)
    inner = (ijk < torch.tensor(res) - 1).all(1)
    r = rows[inner]
    s_v = values.float().double()[r].clone().requires_grad_(True)
    held = torch.stack([values.float().double()[r + strides[k]] for k in range(3)], 1)
    g = held - s_v[:, None]
    loss = 2.0 / len(r) * ((g.norm(dim=1) - 1.0) ** 2).sum()
    (expected,) = torch.autograd.grad(loss, s_v)
    assert torch.allclose(grad[inner, 0].double(), expected, rtol=1e-4, atol=1e-7)
    assert float(grad[~inner].abs().max()) == 0.0


def test_a_saved_sdf_field_loads_as_one():
    from stages.nerf.model import build_model

    field = SDFGridField(BOX, (9, 9, 9), beta_voxels=2.0)
    again = build_model(field.spec())
    assert isinstance(again, SDFGridField) and abs(math.exp(float(again.log_beta.detach())) - 2.0) < 1e-5
    assert type(build_model(GridField(BOX, (9, 9, 9)).spec())) is GridField
