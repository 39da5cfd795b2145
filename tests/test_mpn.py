"""The message-passing networks (``pse_jax.mpn``): relabelling the agents relabels the outputs,
messages carry the other agents' views and the edge offsets, and MAPPO runs with them and
refuses an env without the agent graph."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wildlife import WildlifeState, make_wildlife
from pse_jax.equivariant import Rep, equivariant_basis, trivial
from pse_jax.experiment import UsageError, build, compose
from pse_jax.mpn import MPN, MPNActor, MPNCritic, graph_error, graph_reps, message_sum, others

ENV = make_wildlife(obs="egocentric")
N = ENV.n_agents
STATE = WildlifeState(
    agents=jnp.array([[6, 1], [0, 0], [5, 6]], jnp.int32),
    poacher=jnp.array([4, 4], jnp.int32),
    t=jnp.array(7, jnp.int32),
)


def _relabel(state, perm):
    return state.replace(agents=state.agents[jnp.asarray(perm)])


@pytest.mark.parametrize("perm", [(1, 0, 2), (2, 0, 1)])
def test_relabelling_the_agents_relabels_actor_and_critic_outputs(perm):
    actor, critic = MPNActor(N, 5), MPNCritic(N)
    obs, gstate = ENV.observe(STATE), ENV.global_state(STATE)
    h, resets = jnp.zeros((N, 1)), jnp.zeros((1, N), bool)
    pa = jax.jit(actor.init)(jax.random.PRNGKey(0), h, obs[None], resets)
    pc = jax.jit(critic.init)(jax.random.PRNGKey(1), gstate)
    moved = _relabel(STATE, perm)
    act, value = jax.jit(actor.apply), jax.jit(critic.apply)  # eagerly: seconds per call
    _, logits = act(pa, h, obs[None], resets)
    _, logits_p = act(pa, h, ENV.observe(moved)[None], resets)
    np.testing.assert_allclose(logits_p[0], logits[0][jnp.asarray(perm)], atol=1e-5)
    np.testing.assert_allclose(
        value(pc, ENV.global_state(moved)), value(pc, gstate)[jnp.asarray(perm)], atol=1e-5
    )


def test_messages_carry_the_other_agents_views_and_the_offsets():
    """Agent 0's output changes when only agent 1's view, or only agent 0's offset to agent 1,
    changes: the node inputs and the edges both reach it through the messages."""
    net = MPN(N, 5, head_gain=1.0)
    obs = ENV.observe(STATE)
    params = net.init(jax.random.PRNGKey(0), obs)
    out = net.apply(params, obs)
    other_view = obs.at[1, 2 * (N - 1) :].set(jnp.roll(obs[1, 2 * (N - 1) :], 3))
    other_edge = obs.at[0, 0].add(1.0)
    assert not np.allclose(net.apply(params, other_view)[0], out[0], atol=1e-4)
    assert not np.allclose(net.apply(params, other_edge)[0], out[0], atol=1e-4)


@pytest.mark.parametrize("n_agents", [2, 4])
def test_message_sum_is_the_concatenated_layers_summed_over_senders(n_agents):
    """``message_sum`` applies the message layers in parts; the plain form concatenates
    ``[h_i, h_j, e_ij]`` for every edge, applies both layers and sums over the senders."""
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    w, e, out = 8, 2, 5
    h = jax.random.normal(keys[0], (3, n_agents, w))
    edges = jax.random.normal(keys[1], (3, n_agents, n_agents - 1, e))
    first = jax.random.normal(keys[2], (2 * w + e, w)), jax.random.normal(keys[3], (w,))
    second = jax.random.normal(keys[4], (w, out)), jax.random.normal(keys[5], (out,))
    senders = others(n_agents)
    plain = jnp.stack(
        [
            sum(
                jax.nn.relu(
                    jnp.concatenate([h[:, i], h[:, j], edges[:, i, k]], -1) @ first[0] + first[1]
                )
                @ second[0]
                + second[1]
                for k, j in enumerate(senders[i])
            )
            for i in range(n_agents)
        ],
        axis=1,
    )
    np.testing.assert_allclose(
        message_sum(first, second, h, edges, jax.nn.relu), plain, rtol=1e-5, atol=1e-4
    )


def test_graph_error_accepts_only_the_agent_graph():
    assert graph_error(ENV) is None
    assert "offsets" in graph_error(make_wildlife())  # the full observation starts with the poacher


@pytest.mark.slow  # EQ-MPN's training test runs MAPPO through the same MPNActor and MPNCritic
def test_mappo_with_mpn_runs_an_update():
    exp = build(
        compose(
            [
                "env=wildlife",
                "env.obs=egocentric",
                "alg.network=mpn",
                "pse=none",
                "alg.num_envs=2",
                "alg.rollout_len=10",
                "alg.num_minibatches=1",
                "total_steps=40",
                "seeds=1",
            ]
        )
    )
    learner = exp.learner()
    state, metrics = jax.jit(learner.update)(learner.init(jax.random.PRNGKey(0)))
    assert np.isfinite(float(metrics["pg_loss"])) and np.isfinite(float(metrics["value_loss"]))


def test_mappo_refuses_mpn_without_the_agent_graph_or_with_a_gru():
    with pytest.raises(UsageError, match="agent graph"):
        build(compose(["env=wildlife", "alg.network=mpn"]))
    with pytest.raises(UsageError, match="feed-forward"):
        build(
            compose(["env=wildlife", "env.obs=egocentric", "alg.network=mpn", "alg.recurrent=true"])
        )


# ---------------------------------------------------------------------------------------------
# EQ-MPN: equivariant for every element at initialisation and after training; the MPN is not
# ---------------------------------------------------------------------------------------------


# plain MAPPO for 3 small updates at a large learning rate: the weights move visibly
FEW_UPDATES = (
    "pse=none",
    "alg.num_envs=4",
    "alg.rollout_len=10",
    "alg.lr=0.01",
    "total_steps=120",
    "seeds=1",
)


def _equivariance_errors(actor, critic, params, env):
    """Max ``|logits(L_g o) - K_g logits(o)|`` and ``|V(L_g s) - V(s)|`` over every element ``g``
    of ``env``'s group, on random observations and states (4 graphs)."""
    group, n = env.group(), env.n_agents
    obs = jax.random.normal(jax.random.PRNGKey(3), (4, n, env.obs_dim))
    gstate = jax.random.normal(jax.random.PRNGKey(4), (4, env.state_dim))
    h, resets = jnp.zeros((4 * n, 1)), jnp.zeros((1, 4 * n), bool)

    @jax.jit  # one compile: eagerly, the vmapped applies over |G| elements take seconds
    def errors(params):
        def logits(o):
            out = actor.apply(params["actor"], h, o.reshape(1, 4 * n, -1), resets)[1]
            return out.reshape(4, n, -1)

        moved_obs = jnp.einsum("gij,enj->geni", group.obs, obs)
        moved_logits = jax.vmap(logits)(moved_obs)
        want_logits = jnp.einsum("gij,enj->geni", group.action, logits(obs))
        values = jax.vmap(lambda s: critic.apply(params["critic"], s))(
            jnp.einsum("gij,ej->gei", group.state, gstate)
        )
        return jnp.abs(moved_logits - want_logits).max(), jnp.abs(values - values[0]).max()

    pi_err, v_err = errors(params)
    return float(pi_err), float(v_err)


def _init(actor, critic, env):
    return jax.jit(lambda: _init_params(actor, critic, env))()  # one compile, not one per op


def _init_params(actor, critic, env):
    n = env.n_agents
    return {
        "actor": actor.init(
            jax.random.PRNGKey(0),
            jnp.zeros((n, 1)),
            jnp.zeros((1, n, env.obs_dim)),
            jnp.zeros((1, n), bool),
        ),
        "critic": critic.init(jax.random.PRNGKey(1), jnp.zeros((env.state_dim,))),
    }


# C4 is D4's subgroup (-m slow); after training steps: -m slow
# (test_eqmpn_stays_equivariant_after_training_steps, test_rpp_with_a_large_penalty_...)
@pytest.mark.parametrize("group", [pytest.param("c4", marks=pytest.mark.slow), "d4"])
def test_eqmpn_is_equivariant_for_every_element_and_the_mpn_is_not(group):
    env = make_wildlife(obs="egocentric", group=group)
    g = env.group()
    eq_actor = MPNActor(N, 5, reps=graph_reps(g, N, "policy"))
    eq_critic = MPNCritic(N, reps=graph_reps(g, N, "value"))
    pi_err, v_err = _equivariance_errors(eq_actor, eq_critic, _init(eq_actor, eq_critic, env), env)
    assert pi_err < 1e-5 and v_err < 1e-4
    actor, critic = MPNActor(N, 5), MPNCritic(N)
    pi_err, v_err = _equivariance_errors(actor, critic, _init(actor, critic, env), env)
    assert pi_err > 1e-3 and v_err > 1e-2


# equivariance at initialisation stays in the default suite (the weights are basis coefficients)
@pytest.mark.slow
def test_eqmpn_stays_equivariant_after_training_steps():
    exp = build(
        compose(
            [
                "env=wildlife",
                "env.obs=egocentric",
                "alg.network=eqmpn",
                *FEW_UPDATES,
            ]
        )
    )
    learner = exp.learner()
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    start = state.train.params
    update = jax.jit(learner.update)
    for _ in range(3):
        state, _ = update(state)
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), start, state.train.params)
    assert max(jax.tree.leaves(moved)) > 1e-3  # the weights did change
    g = exp.env.group()  # the networks the learner built (default widths, rounds and activation)
    actor, critic = (
        MPNActor(N, 5, reps=graph_reps(g, N, "policy")),
        MPNCritic(N, reps=graph_reps(g, N, "value")),
    )
    pi_err, v_err = _equivariance_errors(actor, critic, state.train.params, exp.env)
    assert pi_err < 1e-5 and v_err < 1e-4


def _char_dim(out: Rep, inp: Rep) -> int:
    """Schur: ``dim Hom_G(inp, out) = mean_g tr out(g) tr inp(g)`` for real orthogonal reps."""
    return int(
        round(np.mean(np.trace(out.mats, axis1=1, axis2=2) * np.trace(inp.mats, axis1=1, axis2=2)))
    )


@pytest.mark.parametrize("group", ["c4", "d4"])
def test_equivariant_basis_has_the_dimension_the_characters_give_and_commutes(group):
    g = make_wildlife(obs="egocentric", group=group).group()
    reps = graph_reps(g, N, "policy")
    pairs = [
        (reps.hidden, reps.node[0]),
        (reps.hidden, reps.hidden),
        (reps.hidden, reps.edge),
        (reps.out, reps.hidden),
        (trivial(g.size), reps.hidden),
    ]
    for out, inp in pairs:
        basis = equivariant_basis(out, inp)
        assert len(basis) == _char_dim(out, inp) > 0
        np.testing.assert_allclose(
            np.einsum("gij,kjl->gkil", out.mats, basis),
            np.einsum("kij,gjl->gkil", basis, inp.mats),
            atol=1e-9,
        )
        np.testing.assert_allclose(
            np.einsum("kij,lij->kl", basis, basis), np.eye(len(basis)), atol=1e-9
        )
    # by hand: the maps from the regular rep to an invariant are multiples of the sum
    (only,) = equivariant_basis(trivial(g.size), reps.hidden)
    np.testing.assert_allclose(np.abs(only), np.full((1, g.size), 1 / np.sqrt(g.size)), atol=1e-9)


def test_mappo_refuses_eqmpn_widths_the_group_does_not_divide():
    with pytest.raises(UsageError, match="multiple of the group's 8 elements"):
        build(
            compose(
                [
                    "env=wildlife",
                    "env.obs=egocentric",
                    "env.group=d4",
                    "alg.network=eqmpn",
                    "alg.hidden=[60]",
                ]
            )
        )


# ---------------------------------------------------------------------------------------------
# RPP (alg.network=rpp): EQ-MPN plus a penalised unconstrained path
# ---------------------------------------------------------------------------------------------


def _rpp_learner(penalty: float):
    exp = build(
        compose(
            [
                "env=wildlife",
                "env.obs=egocentric",
                "env.group=d4",
                "alg.network=rpp",
                f"alg.rpp_penalty={penalty}",
                "alg.hidden=[16,16]",
                *FEW_UPDATES,
            ]
        )
    )
    g = exp.env.group()
    scale = 1.0 / np.sqrt(1.0 + penalty)
    nets = (
        MPNActor(N, 5, (16, 16), reps=graph_reps(g, N, "policy"), free_scale=scale),
        MPNCritic(N, (16, 16), reps=graph_reps(g, N, "value"), free_scale=scale),
    )
    return exp, nets


@pytest.mark.slow  # a D4 EQ-MPN learner compiled: ~1 min; equivariance at init stays default
def test_rpp_with_a_large_penalty_stays_equivariant_after_training_steps():
    """Under D4, a penalty of 1e12 scales the free path by 1e-6: after updates at a large learning
    rate the outputs are equivariant for every element to within 1e-4, as EQ-MPN's are, while
    every free weight has moved; with no penalty the same network starts as far from equivariant
    as an MPN."""
    exp, (actor, critic) = _rpp_learner(1e12)
    learner = exp.learner()
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    start = state.train.params
    update = jax.jit(learner.update)
    for _ in range(3):
        state, metrics = update(state)
    assert np.isfinite(metrics["pg_loss"])
    moved = jax.tree_util.tree_map_with_path(
        lambda path, a, b: float(jnp.abs(a - b).max()) if "free_kernel" in str(path) else None,
        start,
        state.train.params,
    )
    assert min(jax.tree.leaves(moved)) > 1e-4  # the penalty pulled every free kernel
    pi_err, v_err = _equivariance_errors(actor, critic, state.train.params, exp.env)
    assert pi_err < 1e-4 and v_err < 1e-4
    _, (free_actor, free_critic) = _rpp_learner(0.0)
    params = _init(free_actor, free_critic, exp.env)
    pi_err, v_err = _equivariance_errors(free_actor, free_critic, params, exp.env)
    assert pi_err > 1e-3 and v_err > 1e-2


def _fit(net, obs, target, steps=300):
    """Final mean squared error of ``net``'s logits on ``target`` after Adam steps."""
    import optax

    n = obs.shape[1]
    h, resets = jnp.zeros((obs.shape[0] * n, 1)), jnp.zeros((1, obs.shape[0] * n), bool)
    rows = obs.reshape(1, -1, obs.shape[-1])

    def loss(params):
        out = net.apply(params, h, rows, resets)[1].reshape(target.shape)
        return jnp.mean(jnp.square(out - target))

    params = net.init(jax.random.PRNGKey(0), h, rows, resets)
    opt = optax.adam(3e-3)

    def step(carry, _):
        params, opt_state = carry
        grads = jax.grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state)
        return (optax.apply_updates(params, updates), opt_state), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, steps)
    return float(loss(params))


@pytest.mark.slow  # three small networks trained for 300 steps each
def test_rpp_without_a_penalty_fits_a_non_equivariant_target_as_an_mpn_does():
    """The target is a random MPN's logits, which no equivariant network can fit: with no penalty
    the RPP fits it as closely as an MPN of the same widths; EQ-MPN cannot."""
    env = make_wildlife(obs="egocentric")
    g = env.group()
    obs = jax.random.normal(jax.random.PRNGKey(5), (64, N, env.obs_dim))
    teacher = MPNActor(N, 5, (16, 16))
    h, resets = jnp.zeros((64 * N, 1)), jnp.zeros((1, 64 * N), bool)
    rows = obs.reshape(1, -1, env.obs_dim)
    teacher_params = teacher.init(jax.random.PRNGKey(9), h, rows, resets)
    target = 30.0 * teacher.apply(teacher_params, h, rows, resets)[1].reshape(64, N, 5)
    mpn = _fit(MPNActor(N, 5, (16, 16)), obs, target)
    rpp = _fit(
        MPNActor(N, 5, (16, 16), reps=graph_reps(g, N, "policy"), free_scale=1.0), obs, target
    )
    eq = _fit(MPNActor(N, 5, (16, 16), reps=graph_reps(g, N, "policy")), obs, target)
    assert rpp <= 1.25 * mpn + 1e-3, (rpp, mpn)
    assert eq > 3.0 * max(rpp, mpn), (eq, rpp, mpn)


def test_rpp_penalty_out_of_range_is_one_line():
    for bad in ("-1", "nan", "inf"):
        with pytest.raises(UsageError, match="rpp_penalty must be a finite number >= 0"):
            build(
                compose(
                    [
                        "env=wildlife",
                        "env.obs=egocentric",
                        "alg.network=rpp",
                        f"alg.rpp_penalty={bad}",
                    ]
                )
            )
    with pytest.raises(UsageError, match="alg.network=rpp cannot be built for this env's group"):
        build(compose(["env=wildlife", "env.obs=egocentric", "alg.network=rpp", "alg.hidden=[30]"]))
