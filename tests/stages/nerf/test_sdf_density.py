"""The signed-distance parameterisation's maths (VolSDF's Laplace-CDF density, the eikonal term)
against float64 closed forms: a plane and a sphere."""
import math

import pytest
import torch

from stages.nerf.render import (eikonal_loss, grid_gradient, render_weights, sdf_density,
                                sdf_optical_depth_through_plane)

D = torch.float64


@pytest.mark.parametrize("beta", [0.01, 0.1])
def test_density_through_a_plane_integrates_to_the_closed_form(beta):
    # a ray meeting the plane z = 0 head on from z = +1: sdf = 1 - t, the surface at t = 1
    t = torch.linspace(0.0, 2.0, 200_001, dtype=D)
    sigma = sdf_density(1.0 - t, beta)
    deltas = t[1:] - t[:-1]
    mid = 0.5 * (sigma[1:] + sigma[:-1])  # trapezoid rule
    tau = torch.cat([torch.zeros(1, dtype=D), torch.cumsum(mid * deltas, 0)])
    expected = sdf_optical_depth_through_plane(t - 1.0, beta) - sdf_optical_depth_through_plane(torch.tensor(-1.0, dtype=D), beta)
    assert torch.allclose(tau, expected, atol=1e-8, rtol=1e-7)
    # the optical depth at the surface is 1/2 (less what lies before t = 0), and the weights composite to 1
    at_surface = tau[100_000]
    assert abs(float(at_surface) - (0.5 - 0.5 * math.exp(-1 / beta))) < 1e-6
    w, _, _ = render_weights(sigma[:-1][None], deltas[None])  # piecewise constant: exact for its own sums
    assert abs(float(w.sum()) - (1 - math.exp(-float((sigma[:-1] * deltas).sum())))) < 1e-12
    assert abs(float(w.sum()) - (1 - math.exp(-float(expected[-1])))) < 1e-6
    # the expected depth sits near the surface, behind it by the Laplace tail's mean
    depth = float((w * t[:-1]).sum() / w.sum())
    assert abs(depth - 1.0) < 1.5 * beta


def test_density_through_a_sphere_matches_the_plane_up_to_the_centre():
    # a ray through the centre of a sphere of radius r at distance c: sdf = |t - c| - r
    r, c, beta = 0.5, 2.0, 0.02
    t = torch.linspace(0.0, c, 100_001, dtype=D)
    sigma = sdf_density((t - c).abs() - r, beta)
    deltas = t[1:] - t[:-1]
    tau = torch.cat([torch.zeros(1, dtype=D), torch.cumsum(0.5 * (sigma[1:] + sigma[:-1]) * deltas, 0)])
    u = t - (c - r)  # distance past the entry point
    expected = sdf_optical_depth_through_plane(u, beta) - sdf_optical_depth_through_plane(u[:1], beta)
    assert torch.allclose(tau, expected, atol=1e-8, rtol=1e-7)


def test_sdf_density_gradient_is_exact_and_finite_far_away():
    sdf = torch.tensor([-3.0, -0.2, -1e-9, 0.0, 1e-9, 0.05, 0.3, 50.0], dtype=D, requires_grad=True)
    beta = torch.tensor(0.1, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(sdf_density, (sdf, beta), eps=1e-7, atol=1e-6)
    # the closed-form derivative: d sigma / d sdf = -(1/beta^2) (1/2) exp(-|sdf|/beta) on both sides
    s = torch.tensor([-0.3, 0.3], dtype=D, requires_grad=True)
    sdf_density(s, 0.1).sum().backward()
    assert torch.allclose(s.grad, -0.5 * torch.exp(-s.detach().abs() / 0.1) / 0.01, rtol=1e-12)
    huge = sdf_density(torch.tensor([1e6, -1e6], dtype=D), 1e-3)
    assert torch.isfinite(huge).all() and float(huge[0]) == 0.0 and float(huge[1]) == pytest.approx(1e3)


def test_eikonal_term_is_zero_on_a_distance_field_and_not_on_a_scaled_one():
    n = 40
    h = 2.0 / (n - 1)
    axis = torch.linspace(-1, 1, n, dtype=D)
    x, y, z = torch.meshgrid(axis, axis, axis, indexing="ij")
    normal = torch.tensor([1.0, 2.0, -2.0], dtype=D) / 3.0
    plane = x * normal[0] + y * normal[1] + z * normal[2] - 0.1
    assert float(eikonal_loss(grid_gradient(plane, h))) < 1e-24  # central differences are exact on a plane
    sphere = (x ** 2 + y ** 2 + z ** 2).sqrt() - 0.5
    g = grid_gradient(sphere, h)
    inner = torch.stack([x, y, z], -1)[1:-1, 1:-1, 1:-1].norm(dim=-1) > 0.2  # away from the kink at the centre
    assert float(eikonal_loss(g[inner])) < 1e-4
    assert abs(float(eikonal_loss(grid_gradient(2.0 * plane, h))) - 1.0) < 1e-12  # |grad| = 2: (2 - 1)^2
