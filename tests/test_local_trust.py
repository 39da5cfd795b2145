"""``pse.trust=local``: a trust per element and sample, smoothed from the measured states near the
sample (``train.adaptive.local_trust``), and the per-sample image weights it feeds."""

import jax
import jax.numpy as jnp
import numpy as np

from envs.rollout import sample_states
from pse_jax import pse as P
from pse_jax.experiment import build, compose
from pse_jax.pse import PSEConfig
from train import adaptive

GAMMA, SCALE = 0.99, 0.1


def test_a_flat_kernel_gives_every_sample_the_global_trust_of_the_same_measurement():
    """With the kernel's bandwidth far above every distance, each sample's local trust is the
    global trust of the measurement it smooths: same means, same standard errors."""
    exp = build(compose(["env=wildlife", "env.group=d4", "env.noise=6", "pse.measure_samples=16"]))
    env, group, params = exp.env, exp.group, exp.env_params

    @jax.jit  # one compile, not one per eager operation
    def measured_on():
        states = sample_states(env, params, jax.random.PRNGKey(1), 16)
        actions = env.action_space.sample(jax.random.PRNGKey(2), (16, env.n_agents))
        return states, actions, jax.vmap(env.global_state)(states).reshape(16, -1)

    states, actions, features = measured_on()
    pcfg = PSEConfig()
    trust, _, local = jax.jit(
        lambda k: adaptive.measure(env, group, pcfg, GAMMA, k, params, states, actions, features)
    )(jax.random.PRNGKey(3))
    assert local.eps.shape == local.mmd2.shape == (group.size, 16)
    assert float(trust[1:].min()) < 0.5  # the drift breaks something: the check has power
    flat = local.replace(bandwidth=jnp.asarray(1e6))
    every = jax.jit(lambda f: adaptive.local_trust(flat, f, GAMMA, SCALE))(features[:5])  # [5, G]
    np.testing.assert_allclose(every, jnp.broadcast_to(trust, every.shape), rtol=2e-4, atol=1e-6)


def _two_regions(spread: float = 0.02):
    """16 measured states at x = 0, where element 1 breaks (its MMD^2 about 0.05), and 16 at
    x = 10, where it holds (MMD^2 about 0); element 2 holds everywhere."""
    rng = np.random.default_rng(0)
    n, G = 32, 3
    x = np.concatenate([np.zeros(16), np.full(16, 10.0)])
    features = np.stack([x, rng.normal(0, 0.1, n)], -1)
    mmd2 = np.zeros((G, n))
    mmd2[1, :16] = 0.05 + rng.normal(0, spread, 16)
    mmd2[1, 16:] = rng.normal(0, spread, 16)
    mmd2[2] = rng.normal(0, spread, n)
    return adaptive.Local(
        features=jnp.asarray(features, jnp.float32),
        eps=jnp.zeros((G, n)),
        mmd2=jnp.asarray(mmd2, jnp.float32),
        reward_std=jnp.ones((G,)),
        bandwidth=jnp.asarray(1.0),
    )


def test_an_element_is_trusted_where_it_holds_and_not_where_it_breaks():
    local = _two_regions()
    near_break, near_hold = jnp.array([[0.3, 0.0]]), jnp.array([[9.7, 0.0]])
    t_break = np.asarray(adaptive.local_trust(local, near_break, GAMMA, SCALE))[0]
    t_hold = np.asarray(adaptive.local_trust(local, near_hold, GAMMA, SCALE))[0]
    assert t_break[0] == t_hold[0] == 1.0  # the identity
    assert t_break[1] < 0.05 and t_hold[1] > 0.9, (t_break, t_hold)
    assert t_break[2] > 0.9 and t_hold[2] > 0.9
    # the global trust of the same states sits between: it cannot tell the regions apart
    flat = adaptive.local_trust(local.replace(bandwidth=jnp.asarray(1e6)), near_hold, GAMMA, SCALE)
    assert t_break[1] < float(flat[0, 1]) < t_hold[1]
    # a sample far from every measured state takes the nearest ones' trust (no 0/0)
    far = np.asarray(adaptive.local_trust(local, jnp.array([[60.0, 0.0]]), GAMMA, SCALE))[0]
    np.testing.assert_allclose(far, t_hold, rtol=1e-3)


def test_a_breaking_seen_only_over_many_states_is_not_claimed_from_one():
    """The standard error grows as fewer measured states carry a sample's weight: a small
    breaking that the mean over 32 states shows beyond its noise is within one state's noise, so
    a sample whose kernel sees one state trusts the element more than the global rule does."""
    local = _two_regions()
    rng = np.random.default_rng(1)
    small = jnp.asarray(0.02 + rng.normal(0, 0.02, 32), jnp.float32)  # element 2: 0.02 everywhere
    local = local.replace(mmd2=local.mmd2.at[2].set(small), bandwidth=jnp.asarray(0.01))
    j = int(np.argmin(np.asarray(small)[16:])) + 16  # a measured state where it looks smallest
    one = np.asarray(adaptive.local_trust(local, local.features[j : j + 1], GAMMA, SCALE))[0]
    flat = local.replace(bandwidth=jnp.asarray(1e6))
    every = np.asarray(adaptive.local_trust(flat, local.features[j : j + 1], GAMMA, SCALE))[0]
    assert every[2] < 0.9 and one[2] == 1.0, (every, one)


def test_per_sample_shares_draw_and_weigh_each_sample_by_its_own():
    """``pse.images=K`` with a share per sample: each sample's images are drawn in proportion to
    its shares, an element left out for a sample is never drawn for it, and each image's weights
    average, over draws, to that sample's all-element coefficients."""
    pcfg = PSEConfig(floor=0.05)
    trust = jnp.array([[1.0, 0.9, 0.02, 0.3], [1.0, 0.03, 0.8, 0.8]])  # two samples
    weight, share = pcfg.element_weights(0.5, trust)
    coef = P.element_coefficients(share, weight)
    draws = 4000
    images = jax.vmap(lambda k: P.sample_images(k, coef, share, 1, (2,)))(
        jax.random.split(jax.random.PRNGKey(0), draws)
    )  # fields [draws, 2 images, 2 samples]
    drawn = np.asarray(images.element[:, 1])
    assert 2 not in drawn[:, 0] and 1 not in drawn[:, 1]
    np.testing.assert_allclose(np.mean(drawn[:, 0] == 1), 0.9 / 1.2, atol=0.03)
    np.testing.assert_allclose(np.mean(drawn[:, 1] == 2), 0.5, atol=0.03)
    for field in ("data", "entropy", "consistency"):
        w = np.asarray(getattr(images, field))
        c = np.asarray(getattr(coef, field))
        for b in range(2):
            real = w[:, 0, b].mean()
            got = [real * (g == 0) + (w[:, 1, b] * (drawn[:, b] == g)).mean() for g in range(4)]
            np.testing.assert_allclose(got, c[b], atol=0.02, err_msg=f"{field}, sample {b}")
