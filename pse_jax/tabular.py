"""Proposition 1 checked exactly on a small tabular wildlife instance.

On a small torus (default 5x5, 2 agents, one poacher) every state is enumerated, and the env's own
``transition`` is applied to every state, joint action and noise outcome
(``WildlifeMonitoring.noise_outcomes``) to get the exact transition table. Value iteration in JAX
gives ``Q*`` of the discounted problem (capture is terminal, the time limit is dropped). Then,
over all states, joint actions and group elements:

* ``gap   = max |Q*(s, a) - Q*(gs, ga)|`` — what Proposition 1 bounds;
* ``eps   = max |R(s, a) - R(gs, ga)|`` with ``R`` the expected reward;
* ``delta = max |E_{s'~T(s,a)} f(s') - E_{s''~T(gs,ga)} f(g^-1 s'')|`` for ``f = (1 - term) V*``,
  i.e. the MMD of the proof restricted to the function it actually uses (``max_a' Q*``);
* ``bound = (eps + gamma * delta) / (1 - gamma)``.

With ``f = V*`` the proof closes: ``|Q*(s,a) - Q*(gs,ga)| <= eps + gamma (delta + gap)``, so
``gap <= bound``. The check reports how tight the bound is (``gap / bound``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.wildlife import WildlifeMonitoring, WildlifeState, make_params


class TabularCheck(NamedTuple):
    gap: float
    eps: float
    delta: float
    bound: float
    tightness: float  # gap / bound (nan when the bound is 0)
    iterations: int


def enumerate_states(env: WildlifeMonitoring) -> WildlifeState:
    """Every placement of the agents and the poacher (overlaps included), index order."""
    cells = env.size * env.size
    k = env.n_agents + 1
    idx = np.arange(cells**k)
    digits = np.stack([(idx // cells ** (k - 1 - j)) % cells for j in range(k)], axis=1)  # [S, k]
    xy = np.stack([digits // env.size, digits % env.size], axis=-1).astype(np.int32)
    return WildlifeState(
        agents=jnp.asarray(xy[:, :-1]),
        poacher=jnp.asarray(xy[:, -1]),
        t=jnp.zeros((len(idx),), jnp.int32),
    )


def state_index(env: WildlifeMonitoring, state: WildlifeState) -> jax.Array:
    cells = env.size * env.size
    flat = lambda p: p[..., 0] * env.size + p[..., 1]  # noqa: E731
    digits = jnp.concatenate([flat(state.agents), flat(state.poacher)[..., None]], axis=-1)
    weights = cells ** jnp.arange(digits.shape[-1] - 1, -1, -1)
    return (digits * weights).sum(-1)


def joint_actions(env: WildlifeMonitoring) -> jax.Array:
    n_act = env.action_space.n
    idx = np.arange(n_act**env.n_agents)
    return jnp.asarray(
        np.stack([(idx // n_act ** (env.n_agents - 1 - j)) % n_act for j in range(env.n_agents)], 1)
    )


def transition_table(env: WildlifeMonitoring, params, states, actions, chunk: int = 512):
    """``next [S, A, O]`` indices, ``reward [S, A, O]``, ``term [S, A, O]`` and ``probs [O]``."""
    noise, probs = env.noise_outcomes(params)

    def one_state(s):
        def one_action(a):
            def one_outcome(o):
                nxt, r, term, _, _ = env.transition(s, a, o, params)
                return state_index(env, nxt), r.mean(), term

            return jax.vmap(one_outcome)(noise)

        return jax.vmap(one_action)(actions)

    n = states.t.shape[0]
    pad = (-n) % chunk
    padded = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x[:pad]]) if pad else x, states)
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((-1, chunk) + x.shape[1:]), padded)
    nxt, rew, term = jax.lax.map(jax.vmap(one_state), chunks)
    unchunk = lambda x: x.reshape((-1,) + x.shape[2:])[:n]  # noqa: E731
    return unchunk(nxt), unchunk(rew), unchunk(term), probs


def check_proposition1(
    size: int = 5,
    n_agents: int = 2,
    noise: float = 3.0,
    slip: str = "drift",
    gamma: float = 0.9,
    group: str = "c4",
    tol: float = 1e-7,
    max_iterations: int = 2000,
) -> TabularCheck:
    params = make_params(noise)  # validates the level
    gap, eps, delta, iterations = jax.device_get(
        _compiled_check(size, n_agents, slip, group, gamma, tol, max_iterations)(params)
    )
    bound = (float(eps) + gamma * float(delta)) / (1.0 - gamma)
    return TabularCheck(
        gap=float(gap),
        eps=float(eps),
        delta=float(delta),
        bound=bound,
        tightness=float(gap) / bound if bound > 0 else float("nan"),
        iterations=int(iterations),
    )


@functools.cache
def _compiled_check(
    size: int, n_agents: int, slip: str, group: str, gamma: float, tol: float, max_iterations: int
):
    """``params -> (gap, eps, delta, iterations)`` jitted once per instance: the noise level is an
    argument, so every level of a check shares one compile."""
    env = WildlifeMonitoring(size=size, n_agents=n_agents, slip=slip, group_name=group)
    G = env.group()
    states = enumerate_states(env)
    actions = joint_actions(env)
    # index maps of every group element on states and joint actions (constants of the instance)
    perm_states = jnp.stack(
        [state_index(env, env.transform_state(states, G, g)) for g in range(G.size)]
    )
    perm_actions = jnp.stack(
        [state_index_actions(G.action_perm[g][actions], env.action_space.n) for g in range(G.size)]
    )
    inverse = np.asarray(G.inverse)

    @jax.jit
    def check(params):
        nxt, rew, term, probs = transition_table(env, params, states, actions)
        R = jnp.einsum("sao,o->sa", rew, probs)
        cont = (1.0 - term.astype(jnp.float32)) * probs  # [S, A, O]

        def body(carry):
            q, _, it = carry
            v = q.max(axis=1)
            new = R + gamma * jnp.einsum("sao,sao->sa", cont, v[nxt])
            return new, jnp.abs(new - q).max(), it + 1

        def cond(carry):
            return jnp.logical_and(carry[1] > tol, carry[2] < max_iterations)

        q, _, iterations = jax.lax.while_loop(
            cond, body, (jnp.zeros_like(R), jnp.asarray(jnp.inf, R.dtype), 0)
        )
        v = q.max(axis=1)
        expected_next = jnp.einsum("sao,sao->sa", cont, v[nxt])  # E (1 - term) V*(s')
        gap = eps = delta = jnp.zeros(())
        for g in range(G.size):
            gs, ga, inv = perm_states[g], perm_actions[g], perm_states[inverse[g]]
            gap = jnp.maximum(gap, jnp.abs(q - q[gs][:, ga]).max())
            eps = jnp.maximum(eps, jnp.abs(R - R[gs][:, ga]).max())
            moved_back = jnp.einsum("sao,sao->sa", cont[gs][:, ga], v[inv[nxt[gs][:, ga]]])
            delta = jnp.maximum(delta, jnp.abs(expected_next - moved_back).max())
        return gap, eps, delta, iterations

    return check


def state_index_actions(actions: jax.Array, n_act: int) -> jax.Array:
    """Index of joint actions ``[..., n_agents]`` in ``joint_actions`` order."""
    n = actions.shape[-1]
    return (actions * n_act ** jnp.arange(n - 1, -1, -1)).sum(-1)
