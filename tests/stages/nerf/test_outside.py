"""The grid behind the object box (nerf.background=grid): contraction, closed forms, gradients, I/O."""
from __future__ import annotations

import math

import pytest
import torch

from stages.nerf.field import GridField, OutsideGrid, contract, render_grid

BOX = torch.tensor([[-1.0, -2.0, -0.5], [3.0, 2.0, 0.5]])  # centre (1, 0, 0), half sizes (2, 2, 0.5)


def test_contraction_keeps_the_box_and_squeezes_the_rest_into_the_cube():
    inside = torch.tensor([[0.3, -0.9, 1.0], [0.0, 0.0, 0.0]])
    assert torch.equal(contract(inside), inside)
    # n half-sizes out along a ray from the centre lands at 2 - 1/n, in the same direction
    for n in (1.0, 1.5, 4.0, 1e3):
        u = torch.tensor([[n, 0.5 * n, -0.25 * n]])
        c = contract(u)
        assert float(c.abs().max()) == pytest.approx(2.0 - 1.0 / n, rel=1e-6)
        assert torch.allclose(c / c.norm(), u / u.norm(), atol=1e-6)
    # continuous across the box's surface, bounded for coordinates far from the origin
    eps = 1e-4
    a, b = contract(torch.tensor([[1.0 - eps, 0.2, 0.1]])), contract(torch.tensor([[1.0 + eps, 0.2, 0.1]]))
    assert float((a - b).abs().max()) < 3 * eps
    huge = contract(torch.tensor([[1e30, -1e30, 1e29], [-1e38, 0.0, 0.0]]))
    assert torch.isfinite(huge).all() and float(huge.abs().max()) <= 2.0


def _constant(grid: OutsideGrid, sigma: float, rgb_logit=(0.0, 0.0, 0.0)):
    """Every vertex at contracted density ``sigma`` and the given colour logits."""
    with torch.no_grad():
        inverse = sigma if sigma > 30 else math.log(math.expm1(sigma)) if sigma > 0 else -1e4
        raw = inverse - grid.shift
        grid.grid[:, 0] = raw
        for k, v in enumerate(rgb_logit):
            grid.grid[:, 1 + k] = v


def test_constant_density_behind_the_box_composites_like_a_slab():
    """A ray leaving the box along an axis crosses contracted length exactly 1 out to infinity, so a
    constant density sigma (per contracted unit) lets exp(-sigma) of the sky through."""
    g = OutsideGrid(BOX, res=8, samples=64, alpha_init=0.01)
    sky = torch.tensor([0.9, 0.1, 0.4])
    with torch.no_grad():
        g.sky.copy_(torch.logit(sky))
    centre = torch.tensor([[1.0, 0.0, 0.0]])
    dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    exits = torch.tensor([2.0, 2.0, 0.5])  # half sizes along each axis
    for sigma in (0.0, 0.3, 2.0, 50.0):
        _constant(g, sigma, (2.0, -1.0, 0.0))
        rgb = g.render(centre.expand(3, 3), dirs, exits)
        colour = torch.sigmoid(torch.tensor([2.0, -1.0, 0.0]))
        through = math.exp(-sigma)
        want = (1 - through) * colour + through * sky
        assert torch.allclose(rgb, want.expand(3, 3), atol=1e-4), (sigma, rgb, want)


def test_empty_surroundings_show_the_sky_and_rays_from_far_away_stay_finite():
    g = OutsideGrid(BOX, res=8, samples=16, alpha_init=0.01)
    _constant(g, 0.0)
    far_origin = torch.tensor([[1e7, -3e6, 2e6]], dtype=torch.float32)
    o = torch.cat([far_origin, torch.tensor([[1.0, 0.0, 0.0]])])
    d = torch.nn.functional.normalize(torch.tensor([[-1.0, 0.3, -0.2], [0.0, 0.0, 1.0]]), dim=-1)
    rgb = g.render(o, d, torch.tensor([0.0, 0.5]))
    assert torch.allclose(rgb, torch.sigmoid(g.sky).expand(2, 3), atol=1e-6)
    _constant(g, 1e6)
    rgb = g.render(o, d, torch.tensor([0.0, 0.5]))
    assert torch.isfinite(rgb).all()


def test_outside_render_gradients_match_finite_differences_in_float64():
    torch.manual_seed(0)
    g = OutsideGrid(BOX, res=4, samples=8, alpha_init=0.01).double()
    with torch.no_grad():
        g.grid.normal_(0.0, 1.0)
    o = torch.tensor([[1.0, 0.0, 0.0], [-4.0, 1.0, 0.3], [1.0, 0.5, 0.2]], dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, 0.1], [1.0, -0.1, 0.0], [0.1, 0.2, 1.0]],
                                                   dtype=torch.float64), dim=-1)
    t0 = torch.tensor([2.0, 7.0, 0.3], dtype=torch.float64)
    jitter = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)

    def f(grid, sky):
        g._parameters["grid"], g._parameters["sky"] = grid, sky  # the render reads these tensors
        return g.render(o, d, t0, jitter)

    assert torch.autograd.gradcheck(f, (g.grid.detach().clone().requires_grad_(),
                                        g.sky.detach().clone().requires_grad_()), eps=1e-6, atol=1e-6)


def test_the_object_grid_composites_over_the_outside_and_both_survive_their_spec():
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    field = GridField(aabb, (12, 12, 12), 0)
    field.outside = OutsideGrid(aabb, res=8, samples=16, alpha_init=0.01)
    _constant(field.outside, 3.0, (3.0, 3.0, -3.0))  # a yellowish wall all around
    with torch.no_grad():
        field.density.fill_(-30.0)  # an empty box: every ray sees the wall
    # along the box's axis through its centre, where the contracted path out is exactly 1 long
    o = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.0, 5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    near, far = torch.full((2,), 0.1), torch.full((2,), 20.0)
    with torch.no_grad():
        empty = render_grid(field, o, d, near, far, torch.zeros(3))["rgb"]
        wall = (1 - math.exp(-3.0)) * torch.sigmoid(torch.tensor([3.0, 3.0, -3.0])) + \
            math.exp(-3.0) * torch.sigmoid(field.outside.sky)
        assert torch.allclose(empty, wall.expand(2, 3), atol=2e-3)
        field.density.fill_(30.0)  # an opaque box hides it
        full = render_grid(field, o, d, near, far, torch.zeros(3))
        assert float(full["opacity"].min()) > 0.999
    assert field.params() == 12 ** 3 * (1 + 3) + 4 * 8 ** 3 + 3  # the outside grid counts as capacity too
    again = GridField.from_spec(field.spec())
    again.load_state_dict(field.state_dict())
    assert again.outside is not None and torch.equal(again.outside.grid, field.outside.grid)
    assert torch.equal(again.outside.centre, field.outside.centre)
