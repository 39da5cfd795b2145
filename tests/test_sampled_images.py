"""``pse.images=K``: images drawn per real sample (``pse.sample_images``), moved per sample
(``pse.transform_each``), and the MAPPO loss they give an unbiased estimate of the
all-element loss."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.experiment import UsageError, build, compose
from pse_jax.nets import Actor, Critic
from pse_jax.pse import PSEConfig
from train.common import ValueNorm
from train.mappo import MAPPOConfig, PPOBatch, PPOModel, make_learner, ppo_loss
from train.policies import distribution

# ----------------------------------------------------------------------------------------------
# Moving each sample by its own element
# ----------------------------------------------------------------------------------------------


def _random_orthogonal(key, G, d):
    q, _ = jnp.linalg.qr(jax.random.normal(key, (G, d, d)))
    return q.at[0].set(jnp.eye(d))


@pytest.mark.parametrize("kind", ["signed", "dense", "short"])
def test_transform_each_is_the_stacked_transform_picked_per_sample(kind):
    """Image ``i`` of sample ``b`` is ``transform(mats, x)[element[i, b], b]``: by a gather for
    signed permutations, by a product for other matrices and for short vectors; the agent axis
    shares its sample's element."""
    env = core.make("wildlife", group="d4")
    group = env.group()
    mats = {
        "signed": group.obs,
        "dense": _random_orthogonal(jax.random.PRNGKey(0), 5, 6),
        "short": group.action,
    }[kind]
    G, d = mats.shape[0], mats.shape[-1]
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 7, 2, d))  # [L, B, N, d]
    element = jax.random.randint(jax.random.PRNGKey(2), (4, 3, 7), 0, G)
    out = P.transform_each(mats, element, x)
    chex.assert_shape(out, (4, 3, 7, 2, d))
    every = P.transform(mats, x)  # [G, L, B, N, d]
    want = every[element, jnp.arange(3)[None, :, None], jnp.arange(7)[None, None, :]]
    np.testing.assert_allclose(out, want, atol=1e-6)
    flat = P.transform_each(mats, element, x[:, :, 0])  # no agent axis: [L, B, d]
    np.testing.assert_allclose(flat, want[..., 0, :], atol=1e-6)


def test_actions_each_permutes_integer_actions_and_turns_vectors():
    env = core.make("wildlife", group="d4")
    group = env.group()
    actions = jax.random.randint(jax.random.PRNGKey(0), (5, 3), 0, 5)  # [B, N]
    element = jax.random.randint(jax.random.PRNGKey(1), (2, 5), 0, group.size)
    out = P.actions_each(group, element, actions)
    want = P.augment_discrete_actions(group, actions)[element, jnp.arange(5)[None]]
    np.testing.assert_array_equal(out, want)
    nav = core.make("cooperative_navigation", actions="continuous").group()
    vec = jax.random.normal(jax.random.PRNGKey(2), (5, 3, 2))
    np.testing.assert_allclose(
        P.actions_each(nav, element, vec),
        P.augment_actions(nav, vec)[element, jnp.arange(5)[None]],
        atol=1e-6,
    )


# ----------------------------------------------------------------------------------------------
# Shares, the floor and the draws
# ----------------------------------------------------------------------------------------------


def test_an_element_below_the_floor_is_left_out_and_never_drawn():
    pcfg = PSEConfig(floor=0.05)
    trust = jnp.array([1.0, 0.9, 0.04, 0.3])
    weight, share = pcfg.element_weights(0.5, trust)
    np.testing.assert_allclose(share, [1.0, 0.9, 0.0, 0.3])
    np.testing.assert_allclose(weight, [0.1, 0.09, 0.0, 0.03], rtol=1e-6)
    coef = P.element_coefficients(share, weight)
    np.testing.assert_allclose(coef.data, np.array([1.0, 0.9, 0.0, 0.3]) / 2.2, rtol=1e-6)
    np.testing.assert_allclose(coef.entropy, [1 / 3, 1 / 3, 0.0, 1 / 3], rtol=1e-6)
    images = P.sample_images(jax.random.PRNGKey(0), coef, share, 2, (4000,))
    drawn = np.asarray(images.element[1:]).ravel()
    assert 2 not in drawn and 0 not in drawn
    np.testing.assert_allclose(
        np.mean(drawn == 1), 0.9 / 1.2, atol=0.02
    )  # in proportion to the shares
    # drawn in proportion: every image weighs the same (1 - w_e) / K in the surrogate
    np.testing.assert_allclose(images.data[1:], (1.2 / 2.2) / 2, rtol=1e-5)
    # the floor is 0 for runs saved before it existed: nothing is left out
    _, old = PSEConfig(floor=0.0).element_weights(0.5, trust)
    np.testing.assert_allclose(old, trust)


def test_draw_probabilities_with_every_element_left_out_draw_images_that_weigh_nothing():
    share = jnp.array([1.0, 0.0, 0.0, 0.0])
    coef = P.element_coefficients(share, jnp.zeros(4))
    images = P.sample_images(jax.random.PRNGKey(0), coef, share, 1, (16,))
    assert np.all(np.asarray(images.element[1:]) >= 1)
    for w in (images.data, images.entropy, images.consistency):
        np.testing.assert_array_equal(w[1:], 0.0)
    np.testing.assert_allclose(images.data[0], 1.0)


# ----------------------------------------------------------------------------------------------
# The sampled loss estimates the all-element loss without bias
# ----------------------------------------------------------------------------------------------

B = 24  # samples of the fixed batch


def _fixed_batch(env_name: str, continuous: bool):
    """A batch of real reset states with sampled actions, its model, params and per-element
    shares/weights (one element below the floor)."""
    env = core.make(env_name, group="d4", **({"actions": "continuous"} if continuous else {}))
    group, n = env.group(), env.n_agents
    dist = distribution(env.action_space)
    actor = Actor(dist.size, (32, 32), "relu", True, False, 64)
    critic = Critic(n, (32, 32), "relu", True)
    pcfg = PSEConfig(floor=0.05)

    @jax.jit  # one compile for the batch, instead of one per eager operation
    def arrays(key):
        return _batch_arrays(env, actor, critic, dist, continuous, pcfg, key)

    moved, mb, coef, share = arrays(jax.random.PRNGKey(0))
    cfg = MAPPOConfig(pse=pcfg)
    model = PPOModel(actor=actor, critic=critic, dist=dist, group=group, augments=True, n_agents=n)
    return moved, mb, model, cfg, coef, share


def _batch_arrays(env, actor, critic, dist, continuous, pcfg, key):
    n = env.n_agents
    keys = jax.random.split(key, 8)
    obs, states = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(keys[0], B), env.default_params()
    )
    gstate = jax.vmap(env.global_state)(states)
    params = {
        "actor": actor.init(
            keys[1],
            actor.initial_hidden((1, n))[0],
            jnp.zeros((1, n, env.obs_dim)),
            jnp.zeros((1, n), bool),
        ),
        "critic": critic.init(keys[2], jnp.zeros((1, env.state_dim))),
    }
    if continuous:
        params["log_std"] = jnp.array([-0.5, -0.2])
    _, out = actor.apply(
        params["actor"],
        jnp.zeros((B * n, 1)),
        obs.reshape(1, B * n, -1),
        jnp.zeros((1, B * n), bool),
    )
    out = out.reshape(B, n, -1)
    action = dist.sample(keys[3], out, params.get("log_std"))
    logp = dist.log_prob(out, params.get("log_std"), action)
    mb = PPOBatch(
        obs=obs[None],
        gstate=gstate[None],
        action=action[None],
        logp=logp[None, None],
        adv=jax.random.normal(keys[4], (1, B, n)),
        ret=jax.random.normal(keys[5], (1, B, n)),
        start=jnp.zeros((1, B), bool),
        hidden=jnp.zeros((1, B, n, 1)),
        element=jnp.zeros((0, 1, B), jnp.int32),
        element_q=jnp.zeros((0, 1, B)),
    )
    # the params being optimised have moved from the behaviour's: ratios away from 1, some clipped
    moved = jax.tree_util.tree_map(
        lambda p, k: p + 0.3 * jax.random.normal(k, p.shape) * jnp.std(p),
        params,
        jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(params),
            list(jax.random.split(keys[6], len(jax.tree_util.tree_leaves(params)))),
        ),
    )
    trust = jnp.array([1.0, 0.8, 0.02, 0.4, 1.0, 0.15, 0.6, 0.3])  # r180 below the floor
    weight, share = pcfg.element_weights(0.5, trust)
    return moved, mb, P.element_coefficients(share, weight), share


def _loss_and_grad(params, mb, model, cfg, images):
    (loss, _), grads = jax.value_and_grad(ppo_loss, has_aux=True)(
        params, ValueNorm.create(), mb, images, model, cfg
    )
    return loss, jnp.concatenate([jnp.ravel(g) for g in jax.tree_util.tree_leaves(grads)])


def _z_scores(draws, exact):
    """Per component, the distance of the mean over draws to ``exact`` in standard errors
    (components that do not vary between draws must match to float rounding)."""
    draws = np.asarray(draws, np.float64)
    mean, se = draws.mean(0), draws.std(0, ddof=1) / np.sqrt(draws.shape[0])
    scale = np.abs(exact).max() + 1e-12
    varies = se > 1e-6 * scale
    np.testing.assert_allclose(mean[~varies], np.asarray(exact)[~varies], atol=1e-5 * scale)
    return (mean[varies] - np.asarray(exact)[varies]) / se[varies]


DRAWS = 1500


@pytest.mark.parametrize(
    "env_name, continuous, k",
    [
        ("wildlife", False, 1),
        pytest.param("wildlife", False, 3, marks=pytest.mark.slow),
        pytest.param("cooperative_navigation", True, 1, marks=pytest.mark.slow),
    ],
)
def test_sampled_loss_and_gradient_average_to_the_all_element_ones(env_name, continuous, k):
    """On a fixed batch, ``pse.images=K``'s loss (surrogate, entropy, value loss, both consistency
    terms) and its gradient, averaged over many draws, equal the all-element ones within Monte
    Carlo error; the same draws without the importance weights do not (the check has power)."""
    params, mb, model, cfg, coef, share = _fixed_batch(env_name, continuous)
    exact_loss, exact_grad = jax.jit(
        lambda p: _loss_and_grad(p, mb, model, cfg, P.all_images(coef, (1, B)))
    )(params)
    sampled = model._replace(sampled=True)

    def draw(key):
        return _loss_and_grad(
            params, mb, sampled, cfg, P.sample_images(key, coef, share, k, (1, B))
        )

    losses, grads = jax.jit(jax.vmap(draw))(jax.random.split(jax.random.PRNGKey(7), DRAWS))
    z_loss = _z_scores(losses[:, None], np.asarray(exact_loss)[None])
    z = _z_scores(grads, np.asarray(exact_grad))
    assert abs(z_loss).max() < 4.5, z_loss
    assert z.size > 100 and np.abs(z).max() < 6.0 and np.mean(z**2) < 1.5, (
        np.abs(z).max(),
        np.mean(z**2),
    )

    def unweighted(
        key,
    ):  # every image at its element's coefficient over K: biased towards frequent elements
        images = P.sample_images(key, coef, share, k, (1, B))
        c = coef.data[images.element[1:]] / k
        return _loss_and_grad(
            params, mb, sampled, cfg, images._replace(data=images.data.at[1:].set(c))
        )

    _, biased = jax.jit(jax.vmap(unweighted))(jax.random.split(jax.random.PRNGKey(8), DRAWS))
    grads, biased = np.asarray(grads, np.float64), np.asarray(biased, np.float64)
    se = grads.std(0, ddof=1) / np.sqrt(DRAWS)
    varies = se > 1e-6 * np.abs(exact_grad).max()
    z_biased = (biased.mean(0) - np.asarray(exact_grad))[varies] / se[varies]
    assert np.mean(z_biased**2) > 4.0, np.mean(z_biased**2)


@pytest.mark.slow  # the GRU's drawn streams; the default run checks the per-sample estimator above
def test_streams_drawn_by_another_distribution_are_reweighted_without_bias():
    """A GRU's tracked streams were drawn with the shares of an earlier measurement
    (``drawn_images`` with the draw probabilities recorded): the estimate stays unbiased."""
    params, mb, model, cfg, coef, share = _fixed_batch("wildlife", False)
    exact_loss, _ = _loss_and_grad(params, mb, model, cfg, P.all_images(coef, (1, B)))
    earlier = jnp.array(
        [1.0, 0.2, 0.5, 0.4, 1.0, 0.9, 0.6, 0.3]
    )  # every element the current shares use can be drawn
    q = P.draw_probabilities(earlier)
    sampled = model._replace(sampled=True)

    def draw(key):
        element = jax.random.categorical(
            key, jnp.log(jnp.maximum(q, 1e-30)).at[0].set(-jnp.inf), shape=(1, 1, B)
        )
        return _loss_and_grad(params, mb, sampled, cfg, P.drawn_images(coef, element, q[element]))[
            0
        ]

    losses = jax.jit(jax.vmap(draw))(jax.random.split(jax.random.PRNGKey(9), DRAWS))
    assert abs(_z_scores(losses[:, None], np.asarray(exact_loss)[None])).max() < 4.5


# ----------------------------------------------------------------------------------------------
# The learner and the config
# ----------------------------------------------------------------------------------------------

SMALL = dict(num_envs=4, rollout_len=20, update_epochs=2, num_minibatches=2, hidden=(32, 32))


# the feed-forward update is the default job's (tests/test_cli.py); -m slow runs it here too
@pytest.mark.parametrize("recurrent", [pytest.param(False, marks=pytest.mark.slow), True])
def test_an_update_with_one_image_per_sample_is_finite_and_tracks_only_the_drawn_streams(recurrent):
    env = core.make("wildlife", group="d4")
    cfg = MAPPOConfig(
        total_steps=80, recurrent=recurrent, chunk_len=10, pse=PSEConfig(images=1), **SMALL
    )
    learner = make_learner(cfg, env)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    # a GRU tracks the real stream and one drawn image stream per env, not all 8 elements'
    chex.assert_shape(state.hidden, ((2, 4, 3, 64) if recurrent else (1, 4, 3, 1)))
    assert (state.plan is not None) == recurrent
    assert learner.batch_rows == 2 * 3 * (10 if recurrent else 1) * (
        80 // (10 if recurrent else 1) // 2
    )
    state, metrics = jax.jit(learner.update)(state)
    for k in ("pg_loss", "value_loss", "entropy", "consistency", "grad_norm"):
        assert np.isfinite(metrics[k]), k
    assert metrics["consistency"] > 0
    if recurrent:  # each env's stream holds a non-identity element that a share allows
        element = np.asarray(state.plan.element)
        assert element.shape == (1, 4) and np.all((element >= 1) & (element < 8))


@pytest.mark.slow
@pytest.mark.parametrize(
    "network, env_kw",
    [
        ("mpn", dict(obs="egocentric")),
        ("eqmpn", dict(obs="egocentric")),
        ("mlp", dict(actions="continuous")),
    ],
)
def test_an_update_with_sampled_images_runs_for_every_network(network, env_kw):
    name = "cooperative_navigation" if "actions" in env_kw else "wildlife"
    env = core.make(name, **env_kw)
    cfg = MAPPOConfig(total_steps=80, network=network, pse=PSEConfig(images=2), **SMALL)
    learner = make_learner(cfg, env)
    state, metrics = jax.jit(learner.update)(jax.jit(learner.init)(jax.random.PRNGKey(0)))
    for k in ("pg_loss", "value_loss", "consistency", "grad_norm"):
        assert np.isfinite(metrics[k]), k


def test_bad_images_are_refused_in_one_line():
    for bad in (0, -1, "two", True):
        with pytest.raises(ConfigError, match="pse.images must be 'all' or a whole number >= 1"):
            PSEConfig(images=bad)
    with pytest.raises(ConfigError, match="pse.ratio=transformed needs pse.images=all"):
        PSEConfig(images=1, ratio="transformed")
    PSEConfig(images="all", ratio="transformed")
    with pytest.raises(
        ConfigError, match=r"pse.images=4 exceeds the group's 3 non-identity elements \(\|G\| = 4\)"
    ):
        PSEConfig(images=4).num_images(4)
    with pytest.raises(UsageError, match="pse.images=8 exceeds the group's 7"):
        build(compose(["env=wildlife", "env.group=d4", "pse.images=8"]))
    build(compose(["env=wildlife", "env.group=d4", "pse.images=7"]))
    build(
        compose(["env=wildlife", "pse=none", "pse.images=9"])
    )  # nothing is augmented: nothing to refuse


def test_a_run_saved_before_sampled_images_resumes_under_its_own_rule():
    """A config saved before ``pse.images``, ``pse.floor`` and ``pse.replay`` existed resumes with
    every image, no floor and every image stored; its learner state has the layout its
    checkpoints hold (no stream plan; QMIX's buffer rows ``E |G|``); ``stats`` keeps its label."""
    from pse_jax.experiment import resume_config
    from pse_jax.stats import variant
    from train.qmix import QMIXConfig
    from train.qmix import make_learner as qmix_learner

    for alg in ("mappo", "qmix"):
        saved = compose(["env=wildlife", f"alg={alg}"])
        for key in ("images", "floor", "replay"):
            del saved["pse"][key]
        conf = resume_config(saved, ["total_steps=400000"])
        assert (conf["pse"]["images"], conf["pse"]["floor"], conf["pse"]["replay"]) == (
            "all",
            0.0,
            "images",
        )
        assert variant(saved) == variant(conf) == "pse"
        assert build(conf).alg.pse.images == "all"
    assert variant(compose(["env=wildlife", "pse.images=all"])) == "pse-imagesall"
    assert variant(compose(["env=wildlife"])) == "pse"
    env = core.make("wildlife")
    old = MAPPOConfig(
        total_steps=80, recurrent=True, pse=PSEConfig(images="all", floor=0.0), **SMALL
    )
    state = jax.eval_shape(make_learner(old, env).init, jax.random.PRNGKey(0))
    assert state.plan is None and state.hidden.shape[0] == env.group().size
    small = dict(
        num_envs=2,
        rollout_len=10,
        batch_size=4,
        seq_len=10,
        burn_in=2,
        buffer_size=400,
        learning_starts=10,
    )
    for replay, rows in (("images", 2 * env.group().size), ("real", 2)):
        cfg = QMIXConfig(
            total_steps=60,
            pse=PSEConfig(images="all", floor=0.0, replay=replay, measure_samples=16),
            **small,
        )
        buffer = jax.eval_shape(qmix_learner(cfg, env).init, jax.random.PRNGKey(0)).buffer
        assert buffer.experience.obs.shape[0] == rows
