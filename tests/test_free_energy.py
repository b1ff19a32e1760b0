import jax.numpy as jnp
import numpy as np

from pvrnn.free_energy import kl_divergence
from pvrnn.model import Gaussian


def test_kl_matches_direct_formula(rng):
    mq, mp = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    sq, sp = np.exp(rng.normal(size=(7, 3)) * 0.5), np.exp(rng.normal(size=(7, 3)) * 0.5)
    direct = np.sum(np.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5, axis=-1)
    got = kl_divergence(Gaussian(jnp.asarray(mq), jnp.asarray(sq)), Gaussian(jnp.asarray(mp), jnp.asarray(sp)))
    np.testing.assert_allclose(got, direct, rtol=1e-5)


def test_kl_matches_monte_carlo(rng):
    mq, sq, mp, sp = 0.3, 0.5, -0.2, 1.3
    x = mq + sq * rng.standard_normal(2_000_000)
    logq = -0.5 * ((x - mq) / sq) ** 2 - np.log(sq)
    logp = -0.5 * ((x - mp) / sp) ** 2 - np.log(sp)
    mc = np.mean(logq - logp)
    exact = float(kl_divergence(Gaussian(jnp.array([mq]), jnp.array([sq])), Gaussian(jnp.array([mp]), jnp.array([sp]))))
    assert abs(mc - exact) < 5e-3
    assert exact > 0


def test_kl_of_identical_gaussians_is_zero():
    g = Gaussian(jnp.array([0.1, -0.4]), jnp.array([0.3, 2.0]))
    assert abs(float(kl_divergence(g, g))) < 1e-6
