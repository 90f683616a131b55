import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from jpbf.physics import kernels

H = 0.04


def _radial_integral(f, dim):
    """∫ f(r) over the disc/ball of radius H, by quadrature in r."""
    shell = (lambda r: 2 * math.pi * r) if dim == 2 else (lambda r: 4 * math.pi * r * r)
    value, _ = integrate.quad(lambda r: f(r) * shell(r), 0.0, H, epsabs=1e-13, epsrel=1e-12)
    return value


@pytest.mark.parametrize("dim", [2, 3])
def test_poly6_integrates_to_one(dim):
    total = _radial_integral(lambda r: float(kernels.poly6(r * r, H, dim)), dim)
    assert total == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_integrates_to_one(dim):
    total = _radial_integral(lambda r: float(kernels.spiky(r, H, dim)), dim)
    assert total == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_poly6_integrates_to_one_on_a_fine_lattice(dim):
    # An independent check of the normalisation, by a Riemann sum in Cartesian coordinates.
    step = H / 60
    axis = np.arange(-H, H + step / 2, step)
    points = np.stack(np.meshgrid(*[axis] * dim, indexing="ij"), -1).reshape(-1, dim)
    r2 = np.sum(points**2, axis=1)
    assert np.sum(np.asarray(kernels.poly6(r2, H, dim))) * step**dim == pytest.approx(1.0, rel=2e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_kernels_vanish_outside_support(dim):
    assert float(kernels.poly6(H * H * 1.0001, H, dim)) == 0.0
    assert float(kernels.spiky(H * 1.0001, H, dim)) == 0.0
    assert float(kernels.spiky_gradient_scale(H * 1.0001, H, dim)) == 0.0


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_gradient_equals_autodiff(dim):
    rng = np.random.default_rng(dim)
    for _ in range(20):
        x = rng.uniform(-H, H, dim) * 0.7
        r = np.linalg.norm(x)
        auto = jax.grad(lambda p: kernels.spiky(jnp.linalg.norm(p), H, dim))(jnp.asarray(x))
        analytic = kernels.spiky_gradient_scale(r, H, dim) * x
        np.testing.assert_allclose(
            analytic, auto, rtol=1e-10, atol=1e-12 * float(np.max(np.abs(auto)))
        )


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_gradient_constant_is_not_the_common_typo(dim):
    # The magnitude at r → 0 is c·h², with c = 45/(π h⁶) in 3D (not 45/(π h⁵)).
    expected = (45.0 / (math.pi * H**6) if dim == 3 else 30.0 / (math.pi * H**5)) * H * H
    assert kernels.spiky_gradient_constant(dim, H) * H * H == pytest.approx(expected)


def test_safe_distance_has_finite_gradient_at_zero():
    g = jax.grad(lambda x: kernels.safe_distance(jnp.sum(x * x), 1e-8))(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    naive = jax.grad(lambda x: jnp.linalg.norm(x))(jnp.zeros(3))
    assert not np.all(np.isfinite(naive))  # the trap the safe version avoids
