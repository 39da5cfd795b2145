"""Top-down drawings of formation-change episodes, saved as animated GIFs.

``render_episode`` rolls one episode on the device (``lax.scan`` over ``env.step``, one compile)
and only then draws it on the host with matplotlib: the terrain as a grey-scale image (the
walls and obstacle columns of the heightfield included), the obstacles' keep-out circles, each
robot's goal (a cross in its colour), the robot (a disc of its body radius with a heading tick)
and its trail. ``greedy_policy`` steers every robot straight at its goal from its observation;
it is a baseline to look at and a policy for tests.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import AutoReset
from envs.formation import BODY_RADIUS, OBS_GOAL, OBS_HEADING, FormationChange
from envs.rollout import reset_envs
from envs.rollout import rollout as rollout_envs


def greedy_policy(key, obs):
    """Wheel speeds that turn each robot toward its goal and drive when roughly facing it."""
    del key
    heading, goal = obs[:, OBS_HEADING], obs[:, OBS_GOAL]
    cross = heading[:, 0] * goal[:, 1] - heading[:, 1] * goal[:, 0]
    dot = jnp.sum(heading * goal, axis=-1)
    err = jnp.arctan2(cross, dot)  # > 0: the goal is to the left
    forward = jnp.clip(jnp.cos(err), 0.0, 1.0) * jnp.clip(jnp.linalg.norm(goal, axis=-1) / 0.05, 0.0, 1.0)
    turn = jnp.clip(2.0 * err / math.pi, -1.0, 1.0)
    return jnp.clip(jnp.stack([forward - turn, forward + turn], axis=-1), -1.0, 1.0)


def random_policy(key, obs):
    return jax.random.uniform(key, (obs.shape[0], 2), minval=-1.0, maxval=1.0)


def rollout(env: FormationChange, env_params, policy, key, steps: int, policy_carry=None):
    """One episode of ``steps`` control steps (``envs.rollout.rollout`` on one env): the first
    state and per-step positions, headings ``[steps + 1, n, 2]`` and rewards ``[steps, n]``.

    ``policy(key, obs) -> actions``, or with a ``policy_carry`` (a recurrent state)
    ``policy(carry, key, obs) -> (carry, actions)``."""
    if policy_carry is None:
        stateless = policy

        def policy(carry, k, obs):
            return carry, stateless(k, obs)

        policy_carry = jnp.zeros(())

    def one_env(carry, k, obs, starts):
        carry, actions = policy(carry, k, obs[0])
        return carry, actions[None], None

    wrapped = AutoReset(env)
    k_reset, k_roll = jax.random.split(key)
    envs = reset_envs(wrapped, k_reset, env_params, 1)
    *_, trace = rollout_envs(wrapped, env_params, one_env, envs, policy_carry, k_roll, steps, keep_states=True)
    one = lambda tree: jax.tree_util.tree_map(lambda x: x[:, 0], tree)  # noqa: E731  [T, 1, ...] -> [T, ...]
    states, reached = one(trace.env_state), one(trace.next_env_state)
    last = jax.tree_util.tree_map(lambda x: x[-1], reached)
    pos = jnp.concatenate([jax.vmap(env.positions)(states), env.positions(last)[None]])
    head = jnp.concatenate([jax.vmap(env.headings)(states), env.headings(last)[None]])
    return jax.tree_util.tree_map(lambda x: x[0], states), pos, head, trace.reward[:, 0]


def render_episode(env: FormationChange, env_params, policy, key, path, steps: int | None = None,
                   max_frames: int = 60, fps: int = 10, policy_carry=None):
    """Roll one episode with ``policy(key, obs[n, 8]) -> actions[n, 2]`` (or a recurrent policy
    with its ``policy_carry``, see ``rollout``) and save it as a GIF at ``path``; returns the
    episode's rewards ``[steps, n]`` (numpy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle

    steps = int(steps or env.max_steps)
    first, pos, head, reward = jax.jit(rollout, static_argnums=(0, 2, 4))(env, env_params, policy, key, steps, policy_carry)
    pos, head, reward = np.asarray(pos), np.asarray(head), np.asarray(reward)
    hfield = np.asarray(env.hfield(first.terrain, first.obstacles))
    goals, obstacles = np.asarray(first.goals), np.asarray(first.obstacles)

    fig, ax = plt.subplots(figsize=(5, 5))
    w = env.half_width
    ax.imshow(hfield, origin="lower", extent=(-w, w, -w, w), cmap="Greys", vmin=0.0, vmax=env.wall_height)
    for o in obstacles:
        ax.add_patch(Circle(o, env.avoid_radius, fill=False, ls="--", color="tab:red"))
    colours = plt.cm.tab10(np.arange(env.n_agents) % 10)
    ax.scatter(goals[:, 0], goals[:, 1], marker="x", s=80, c=colours)
    trails = [ax.plot([], [], "-", color=c, lw=1)[0] for c in colours]
    bodies = [ax.add_patch(Circle((0, 0), BODY_RADIUS, color=c)) for c in colours]
    ticks = [ax.plot([], [], "k-", lw=2)[0] for _ in colours]
    title = ax.set_title("")
    ax.set_xlim(-w, w), ax.set_ylim(-w, w), ax.set_aspect("equal")
    frames = np.unique(np.linspace(0, steps, min(max_frames, steps + 1)).round().astype(int))

    def draw(t):
        for i in range(env.n_agents):
            trails[i].set_data(pos[: t + 1, i, 0], pos[: t + 1, i, 1])
            bodies[i].center = pos[t, i]
            tip = pos[t, i] + 1.5 * BODY_RADIUS * head[t, i]
            ticks[i].set_data([pos[t, i, 0], tip[0]], [pos[t, i, 1], tip[1]])
        title.set_text(f"step {t}/{steps}  return {reward[:t].mean(axis=1).sum():.1f}")
        return trails + bodies + ticks + [title]

    FuncAnimation(fig, draw, frames=frames).save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return reward
