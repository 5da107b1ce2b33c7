"""Tests of `jaxrig.gaussians`: rotations, covariances, SH basis."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxrig.gaussians import (
    Gaussians,
    covariances,
    eval_sh,
    num_sh_coeffs,
    quat_to_rotmat,
    sh_degree_of,
)


def test_quat_to_rotmat_matches_jaxlie_and_ignores_norm():
    q = jax.random.normal(jax.random.PRNGKey(0), (20, 4))
    r = quat_to_rotmat(q * 3.7)
    ref = jax.vmap(lambda x: jaxlie.SO3(x / jnp.linalg.norm(x)).as_matrix())(q)
    np.testing.assert_allclose(np.asarray(r), np.asarray(ref), atol=1e-5)
    eye = np.broadcast_to(np.eye(3), (20, 3, 3))
    np.testing.assert_allclose(np.asarray(r @ jnp.swapaxes(r, -1, -2)), eye, atol=1e-5)


def test_covariance_eigen_decomposition():
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    ls = jax.random.uniform(k[0], (10, 3), minval=-2, maxval=1)
    q = jax.random.normal(k[1], (10, 4))
    cov = np.asarray(covariances(ls, q), np.float64)
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-6)
    ev = np.sort(np.linalg.eigvalsh(cov), axis=-1)
    np.testing.assert_allclose(ev, np.sort(np.exp(2 * np.asarray(ls)), axis=-1), rtol=1e-4)
    # Local axis i maps to column i of R with variance exp(2 ls_i).
    r = np.asarray(quat_to_rotmat(q))
    for i in range(3):
        v = r[:, :, i]
        np.testing.assert_allclose(
            np.einsum("ni,nij,nj->n", v, cov, v), np.exp(2 * np.asarray(ls[:, i])), rtol=1e-4
        )


def test_sh_basis_is_orthonormal_on_the_sphere():
    """Gauss-Legendre x uniform quadrature: exact for the degree <= 6 products."""
    nt, nphi = 12, 24
    x, wt = np.polynomial.legendre.leggauss(nt)  # cos(theta)
    phi = np.arange(nphi) * 2 * np.pi / nphi
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    dirs = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3)
    w = (np.repeat(wt, nphi) * 2 * np.pi / nphi).reshape(-1)
    k = num_sh_coeffs(3)
    # Evaluate each basis function separately with a one-hot coefficient.
    basis = []
    for i in range(k):
        sh = jnp.zeros((dirs.shape[0], k, 3)).at[:, i, 0].set(1.0)
        basis.append(np.asarray(eval_sh(sh, jnp.asarray(dirs, jnp.float32))[:, 0], np.float64))
    b = np.stack(basis, 1)
    gram = (b * w[:, None]).T @ b
    np.testing.assert_allclose(gram, np.eye(k), atol=1e-5)


@pytest.mark.parametrize("deg", [0, 1, 2, 3])
def test_sh_degree_truncation(deg):
    """Degree d uses exactly the first (d+1)^2 coefficients of the degree-3 expansion."""
    k = jax.random.split(jax.random.PRNGKey(2), 2)
    sh3 = jax.random.normal(k[0], (5, 16, 3))
    d = jax.random.normal(k[1], (5, 3))
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    n = num_sh_coeffs(deg)
    padded = sh3.at[:, n:].set(0.0)
    np.testing.assert_allclose(
        np.asarray(eval_sh(sh3[:, :n], d)), np.asarray(eval_sh(padded, d)), atol=1e-6
    )
    if deg == 0:
        np.testing.assert_allclose(
            np.asarray(eval_sh(sh3[:, :1], d)), 0.28209479177387814 * np.asarray(sh3[:, 0]),
            rtol=1e-6,
        )


def test_degree_helpers_and_empty():
    assert [sh_degree_of(num_sh_coeffs(d)) for d in range(4)] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        sh_degree_of(5)
    with pytest.raises(ValueError):
        sh_degree_of(25)
    g = Gaussians.empty(7, sh_degree=2)
    assert g.capacity == 7 and g.sh_degree == 2 and g.sh.shape == (7, 9, 3)
    assert not bool(jnp.any(g.alive)) and bool(jnp.all(g.finite_mask()))
    o = g.opacities()
    assert o.shape == (7,) and np.allclose(np.asarray(o), 0.5)
