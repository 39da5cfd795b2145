"""The message-passing networks (``pse_jax.mpn``): relabelling the agents relabels the outputs,
messages carry the other agents' views and the edge offsets, and MAPPO runs with them and
refuses an env without the agent graph."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wildlife import WildlifeState, make_wildlife
from pse_jax.experiment import UsageError, build, compose
from pse_jax.mpn import MPN, MPNActor, MPNCritic, graph_error

ENV = make_wildlife(obs="egocentric")
N = ENV.n_agents
STATE = WildlifeState(agents=jnp.array([[6, 1], [0, 0], [5, 6]], jnp.int32), poacher=jnp.array([4, 4], jnp.int32),
                      t=jnp.array(7, jnp.int32))


def _relabel(state, perm):
    return state.replace(agents=state.agents[jnp.asarray(perm)])


@pytest.mark.parametrize("perm", [(1, 0, 2), (2, 0, 1)])
def test_relabelling_the_agents_relabels_actor_and_critic_outputs(perm):
    actor, critic = MPNActor(N, 5), MPNCritic(N)
    obs, gstate = ENV.observe(STATE), ENV.global_state(STATE)
    pa = actor.init(jax.random.PRNGKey(0), jnp.zeros((N, 1)), obs[None], jnp.zeros((1, N), bool))
    pc = critic.init(jax.random.PRNGKey(1), gstate)
    moved = _relabel(STATE, perm)
    _, logits = actor.apply(pa, jnp.zeros((N, 1)), obs[None], jnp.zeros((1, N), bool))
    _, logits_p = actor.apply(pa, jnp.zeros((N, 1)), ENV.observe(moved)[None], jnp.zeros((1, N), bool))
    np.testing.assert_allclose(logits_p[0], logits[0][jnp.asarray(perm)], atol=1e-5)
    np.testing.assert_allclose(critic.apply(pc, ENV.global_state(moved)), critic.apply(pc, gstate)[jnp.asarray(perm)],
                               atol=1e-5)


def test_messages_carry_the_other_agents_views_and_the_offsets():
    """Agent 0's output changes when only agent 1's view, or only agent 0's offset to agent 1,
    changes: the node inputs and the edges both reach it through the messages."""
    net = MPN(N, 5, head_gain=1.0)
    obs = ENV.observe(STATE)
    params = net.init(jax.random.PRNGKey(0), obs)
    out = net.apply(params, obs)
    other_view = obs.at[1, 2 * (N - 1):].set(jnp.roll(obs[1, 2 * (N - 1):], 3))
    other_edge = obs.at[0, 0].add(1.0)
    assert not np.allclose(net.apply(params, other_view)[0], out[0], atol=1e-4)
    assert not np.allclose(net.apply(params, other_edge)[0], out[0], atol=1e-4)


def test_graph_error_accepts_only_the_agent_graph():
    assert graph_error(ENV) is None
    assert "offsets" in graph_error(make_wildlife())  # the full observation starts with the poacher


def test_mappo_with_mpn_runs_an_update():
    exp = build(compose(["env=wildlife", "env.obs=egocentric", "alg.network=mpn", "pse=none", "alg.num_envs=2",
                         "alg.rollout_len=10", "alg.num_minibatches=1", "total_steps=40", "seeds=1"]))
    learner = exp.learner()
    state, metrics = jax.jit(learner.update)(learner.init(jax.random.PRNGKey(0)))
    assert np.isfinite(float(metrics["pg_loss"])) and np.isfinite(float(metrics["value_loss"]))


def test_mappo_refuses_mpn_without_the_agent_graph_or_with_a_gru():
    with pytest.raises(UsageError, match="agent graph"):
        build(compose(["env=wildlife", "alg.network=mpn"]))
    with pytest.raises(UsageError, match="feed-forward"):
        build(compose(["env=wildlife", "env.obs=egocentric", "alg.network=mpn", "alg.recurrent=true"]))
