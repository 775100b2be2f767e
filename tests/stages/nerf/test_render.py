"""Volume-rendering math against closed forms, gradcheck and hard cases."""
import math

import pytest
import torch

from stages.nerf.render import (accumulated_opacity, composite, density_normals, distortion_loss, expected_depth,
                                median_depth, ray_aabb, render_weights, uniform_intervals)

D = torch.float64


def slab(sigma, a, b, n, t_max=None):
    """One ray sampled on [0, t_max] with density sigma on [a, b] and 0 elsewhere (edges at a and b)."""
    t_max = t_max or b
    t = torch.cat([torch.linspace(0, a, n + 1, dtype=D)[:-1], torch.linspace(a, b, n + 1, dtype=D)])
    if t_max > b:
        t = torch.cat([t, torch.linspace(b, t_max, n + 1, dtype=D)[1:]])
    starts, ends = t[:-1][None], t[1:][None]
    mid = 0.5 * (starts + ends)
    s = torch.where((mid > a) & (mid < b), torch.tensor(sigma, dtype=D), torch.tensor(0.0, dtype=D))
    return s, starts, ends


def test_constant_slab_closed_forms():
    sigma, a, b = 2.5, 1.0, 1.8
    L = b - a
    s, t0, t1 = slab(sigma, a, b, 4000, t_max=3.0)
    w, T, alpha = render_weights(s, t1 - t0)
    assert accumulated_opacity(w).item() == pytest.approx(1 - math.exp(-sigma * L), abs=1e-12)
    colour = torch.tensor([0.2, 0.5, 0.9], dtype=D)
    bg = torch.tensor([1.0, 1.0, 1.0], dtype=D)
    c = composite(w, colour.expand(1, w.shape[1], 3), bg)
    op = 1 - math.exp(-sigma * L)
    assert torch.allclose(c[0], colour * op + bg * (1 - op), atol=1e-12)
    # E[t] = a + 1/sigma - L e^{-sigma L} / (1 - e^{-sigma L})
    exact = a + 1 / sigma - L * math.exp(-sigma * L) / op
    assert expected_depth(w, t0, t1).item() == pytest.approx(exact, abs=1e-6)


def test_two_layers_are_the_over_operator():
    # layer A on [1,1.2] and layer B on [2,2.5], constant colours: exactly C_A a_A + C_B a_B (1 - a_A)
    t = torch.tensor([[0.0, 1.0, 1.2, 2.0, 2.5, 3.0]], dtype=D)
    sA, sB = 3.0, 1.7
    sigma = torch.tensor([[0.0, sA, 0.0, sB, 0.0]], dtype=D)
    w, _, _ = render_weights(sigma, t[:, 1:] - t[:, :-1])
    CA, CB = torch.tensor([1.0, 0.0, 0.3], dtype=D), torch.tensor([0.1, 0.8, 0.4], dtype=D)
    colours = torch.stack([CA, CA, CA, CB, CB])[None]
    aA, aB = 1 - math.exp(-sA * 0.2), 1 - math.exp(-sB * 0.5)
    assert torch.allclose(composite(w, colours)[0], CA * aA + CB * aB * (1 - aA), atol=1e-14)


def test_median_depth_of_a_step_density():
    sigma, a = 1.3, 1.0
    s, t0, t1 = slab(sigma, a, 4.0, 7)  # coarse sampling: the median is still exact
    assert median_depth(s, t0, t1).item() == pytest.approx(a + math.log(2) / sigma, abs=1e-12)
    # too thin to reach 0.5: no median, the fallback comes back
    s2, t0, t1 = slab(0.1, 1.0, 2.0, 5)
    assert median_depth(s2, t0, t1, fallback=-1.0).item() == -1.0


def test_gradcheck_renderer_float64():
    torch.manual_seed(0)
    R, S = 3, 6
    t = torch.sort(torch.rand(R, S + 1, dtype=D) * 4, dim=-1).values
    sigma = (torch.rand(R, S, dtype=D) * 3).requires_grad_()
    colours = torch.rand(R, S, 3, dtype=D).requires_grad_()

    def f(sigma, colours):
        w, _, _ = render_weights(sigma, t[:, 1:] - t[:, :-1])
        return composite(w, colours, 1.0), expected_depth(w, t[:, :-1], t[:, 1:]), \
            median_depth(sigma, t[:, :-1], t[:, 1:], fallback=0.0)

    assert torch.autograd.gradcheck(f, (sigma, colours), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("case", ["zero", "huge", "zero_delta", "one_t", "empty"])
def test_hard_cases_finite_forward_and_backward(case):
    R, S = 4, 16
    t = torch.linspace(0.5, 2.5, S + 1, dtype=torch.float32).expand(R, S + 1).clone()
    sigma = torch.full((R, S), 1.0)
    if case == "zero":
        sigma = torch.zeros(R, S)
    elif case == "huge":
        sigma = torch.full((R, S), 1e8)
    elif case == "zero_delta":
        t[:, 5:9] = t[:, 5:6]
    elif case == "one_t":
        t = torch.full((R, S + 1), 1.3)
    elif case == "empty":
        R = 0
        t, sigma = t[:0], sigma[:0]
    sigma = sigma.clone().requires_grad_()
    rgb = torch.rand(R, S, 3, requires_grad=True)
    w, T, alpha = render_weights(sigma, t[:, 1:] - t[:, :-1])
    c = composite(w, rgb, torch.ones(3))
    d = expected_depth(w, t[:, :-1], t[:, 1:], fallback=2.5)
    m = median_depth(sigma, t[:, :-1], t[:, 1:], fallback=2.5)
    loss = c.sum() + d.sum() + m.sum()
    loss.backward()
    for x in (w, T, c, d, m, sigma.grad, rgb.grad):
        assert torch.isfinite(x).all()
    acc = accumulated_opacity(w)
    assert ((acc >= 0) & (acc <= 1 + 1e-6)).all()
    assert ((c >= 0) & (c <= 1 + 1e-6)).all()
    if case == "zero" or case == "one_t":
        assert torch.allclose(acc, torch.zeros_like(acc)) and torch.allclose(c, torch.ones_like(c))
        assert torch.allclose(d, torch.full_like(d, 2.5))
    if case == "huge":  # everything stops at the first interval
        assert torch.allclose(acc, torch.ones_like(acc))
        assert torch.allclose(d, 0.5 * (t[:, 0] + t[:, 1]))


def test_ray_aabb_hard_cases():
    aabb = torch.tensor([[-1.0, -1, -1], [1, 1, 1]], dtype=D)
    o = torch.tensor([[-3.0, 0, 0],    # straight through, along +x (y, z components exactly 0)
                      [-3.0, 2, 0],    # parallel to the box, outside the y slab: miss
                      [0.0, 0, 0],     # camera inside the box
                      [-3.0, 1, 0],    # grazing the y = 1 face, parallel to it
                      [-3.0, -3, 0]], dtype=D)
    d = torch.tensor([[1.0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 0], [-1, 0, 0]], dtype=D)
    tn, tf, hit = ray_aabb(o, d, aabb)
    assert hit.tolist() == [True, False, True, True, False]
    assert tn[0].item() == 2.0 and tf[0].item() == 4.0
    assert tn[2].item() == 0.0 and tf[2].item() == 1.0
    assert torch.isfinite(tn).all() and torch.isfinite(tf).all()
    # far from the origin: a normalised scene 1e5 away still intersects exactly in float64
    off = torch.tensor([1e5, -2e5, 30.0], dtype=D)
    tn2, tf2, hit2 = ray_aabb(o + off, d, aabb + off)
    assert hit2.tolist() == hit.tolist() and torch.allclose(tn2[hit2], tn[hit], atol=1e-9)


def test_stratified_intervals_tile_the_range():
    tn, tf = torch.tensor([0.5, 1.0]), torch.tensor([2.5, 4.0])
    s, e = uniform_intervals(tn, tf, 8, jitter=torch.rand(2, 8, generator=torch.Generator().manual_seed(0)))
    assert torch.allclose(s[:, 0], tn) and torch.allclose(e[:, -1], tf)
    assert torch.allclose(s[:, 1:], e[:, :-1]) and (e > s).all()


def test_normals_from_density_gradient_of_a_sphere():
    def density(x):
        return torch.sigmoid(-(x.norm(dim=-1) - 1.0) * 20) * 50

    p = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0.6, 0.8, 0]], dtype=D)
    assert torch.allclose(density_normals(density, p), p, atol=1e-9)


def test_distortion_loss_against_the_double_sum_and_closed_forms():
    g = torch.Generator().manual_seed(3)
    w = torch.rand(5, 40, generator=g, dtype=D) / 20
    t = torch.cumsum(torch.rand(5, 40, generator=g, dtype=D) + 0.01, -1)
    delta = torch.rand(5, 40, generator=g, dtype=D) * 0.01
    brute = (w[:, :, None] * w[:, None, :] * (t[:, :, None] - t[:, None, :]).abs()).sum((1, 2)) \
        + (w ** 2 * delta).sum(-1) / 3
    assert torch.allclose(distortion_loss(w, t, delta), brute, rtol=1e-12, atol=1e-15)
    # one opaque interval of length d: w^2 d / 3; two spikes a distance L apart: 2 w1 w2 L
    assert distortion_loss(torch.tensor([[1.0]], dtype=D), torch.tensor([[2.0]], dtype=D),
                           torch.tensor([[0.3]], dtype=D)).item() == pytest.approx(0.1, rel=1e-12)
    two = distortion_loss(torch.tensor([[0.5, 0.0, 0.25]], dtype=D), torch.tensor([[1.0, 7.0, 3.0]], dtype=D),
                          torch.zeros(1, 3, dtype=D))
    assert two.item() == pytest.approx(2 * 0.5 * 0.25 * 2.0, rel=1e-12)
    # the same weight spread wider costs more: what pulls floaters and smeared surfaces together
    mid = torch.linspace(0, 1, 11, dtype=D)[None]
    tight = torch.zeros(1, 11, dtype=D).index_fill(1, torch.tensor([5]), 1.0)
    spread = torch.full((1, 11), 1 / 11, dtype=D)
    assert distortion_loss(spread, mid, torch.full_like(mid, 0.1)) > distortion_loss(tight, mid, torch.full_like(mid, 0.1))


def test_distortion_loss_gradcheck_and_padding():
    g = torch.Generator().manual_seed(4)
    sigma = (torch.rand(3, 12, generator=g, dtype=D) * 4).requires_grad_(True)
    t = torch.cumsum(torch.rand(3, 12, generator=g, dtype=D) + 0.05, -1)
    delta = torch.full_like(t, 0.05)

    def f(s):
        w, _, _ = render_weights(s, delta)
        return distortion_loss(w, t, delta)

    assert torch.autograd.gradcheck(f, (sigma,))
    # zero-weight padding after the samples (the marcher's layout) changes nothing, whatever its t
    w, _, _ = render_weights(sigma.detach(), delta)
    padded = distortion_loss(torch.cat([w, torch.zeros(3, 4, dtype=D)], 1),
                             torch.cat([t, torch.full((3, 4), -50.0, dtype=D)], 1),
                             torch.cat([delta, torch.zeros(3, 4, dtype=D)], 1))
    assert torch.allclose(padded, distortion_loss(w, t, delta), rtol=1e-12)
