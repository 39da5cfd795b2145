"""Top-down drawings of formation-change episodes: animated GIFs and still-frame strips.

``episode`` rolls one episode on the device (``lax.scan`` over ``env.step``, one compile); the
host then draws it with matplotlib (``save_movie``, ``save_strip``, one panel or row per episode, so
two policies can be drawn side by side on the same seeded start): the terrain as a grey-scale
image (the walls of the heightfield included), the obstacle columns (black discs) in their
keep-out circles, each robot's goal (a cross in its colour), the robot (a disc of its body radius
with a heading tick) and its trail. ``greedy_policy`` steers every robot straight at its goal from
its observation; it is a baseline to look at and a policy for tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import AutoReset
from envs.formation.env import OBS_GOAL, OBS_HEADING, FormationChange
from envs.formation.model import BODY_RADIUS
from envs.rollout import reset_envs
from envs.rollout import rollout as rollout_envs


def greedy_policy(key, obs):
    """Wheel speeds that turn each robot toward its goal and drive when roughly facing it."""
    del key
    heading, goal = obs[:, OBS_HEADING], obs[:, OBS_GOAL]
    cross = heading[:, 0] * goal[:, 1] - heading[:, 1] * goal[:, 0]
    dot = jnp.sum(heading * goal, axis=-1)
    err = jnp.arctan2(cross, dot)  # > 0: the goal is to the left
    forward = jnp.clip(jnp.cos(err), 0.0, 1.0) * jnp.clip(
        jnp.linalg.norm(goal, axis=-1) / 0.05, 0.0, 1.0
    )
    turn = jnp.clip(2.0 * err / math.pi, -1.0, 1.0)
    return jnp.clip(jnp.stack([forward - turn, forward + turn], axis=-1), -1.0, 1.0)


def random_policy(key, obs):
    return jax.random.uniform(key, (obs.shape[0], 2), minval=-1.0, maxval=1.0)


def rollout(env: FormationChange, env_params, policy, key, steps: int, policy_carry=None):
    """One episode of ``steps`` control steps (``envs.rollout.rollout`` on one env): the first
    state, per-step positions, headings ``[steps + 1, n, 2]``, rewards ``[steps, n]`` and MuJoCo
    ``qpos [steps + 1, nq]``.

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
    *_, trace = rollout_envs(
        wrapped, env_params, one_env, envs, policy_carry, k_roll, steps, keep_states=True
    )
    one = lambda tree: jax.tree_util.tree_map(lambda x: x[:, 0], tree)  # noqa: E731  [T, 1, ...] -> [T, ...]
    states, reached = one(trace.env_state), one(trace.next_env_state)
    last = jax.tree_util.tree_map(lambda x: x[-1], reached)
    pos = jnp.concatenate([jax.vmap(env.positions)(states), env.positions(last)[None]])
    head = jnp.concatenate([jax.vmap(env.headings)(states), env.headings(last)[None]])
    qpos = jnp.concatenate([states.qpos, last.qpos[None]])
    return jax.tree_util.tree_map(lambda x: x[0], states), pos, head, trace.reward[:, 0], qpos


class FormationEpisode(NamedTuple):
    """One rolled-out episode, on the host: what the drawings need."""

    pos: np.ndarray  # [steps + 1, n, 2] robot positions
    head: np.ndarray  # [steps + 1, n, 2] unit headings
    reward: np.ndarray  # [steps, n]
    hfield: np.ndarray  # the episode's heightfield image
    goals: np.ndarray  # [n, 2]
    obstacles: np.ndarray  # [k, 2]
    qpos: np.ndarray  # [steps + 1, nq] every MuJoCo joint position (for 3-D drawings)

    @property
    def steps(self) -> int:
        return self.reward.shape[0]


def episode(
    env: FormationChange, env_params, policy, key, steps: int | None = None, policy_carry=None
):
    """``FormationEpisode`` of one episode of ``policy`` (see ``rollout``), ``env.max_steps`` long
    by default; the same ``key`` gives the same start (terrain, robots, goals) to any policy."""
    steps = int(steps or env.max_steps)
    first, pos, head, reward, qpos = jax.jit(rollout, static_argnums=(0, 2, 4))(
        env, env_params, policy, key, steps, policy_carry
    )
    return FormationEpisode(
        np.asarray(pos),
        np.asarray(head),
        np.asarray(reward),
        np.asarray(env.hfield(first.terrain)),
        np.asarray(first.goals),
        np.asarray(first.obstacles),
        np.asarray(qpos),
    )


def _panel(ax, env: FormationChange, ep: FormationEpisode, label: str = ""):
    """Draw ``ep``'s terrain, keep-out circles and goals on ``ax``; returns ``draw(t)``, which puts
    the robots, their trails and the title at step ``t`` and returns the artists it changed."""
    import matplotlib
    from matplotlib.patches import Circle

    w = env.half_width
    ax.imshow(
        ep.hfield,
        origin="lower",
        extent=(-w, w, -w, w),
        cmap="Greys",
        vmin=0.0,
        vmax=env.wall_height,
    )
    for o in ep.obstacles:
        ax.add_patch(Circle(o, env.obstacle_radius, color="black"))
        ax.add_patch(Circle(o, env.avoid_radius, fill=False, ls="--", color="tab:red"))
    colours = matplotlib.colormaps["tab10"](np.arange(env.n_agents) % 10)
    ax.scatter(ep.goals[:, 0], ep.goals[:, 1], marker="x", s=80, c=colours)
    trails = [ax.plot([], [], "-", color=c, lw=1)[0] for c in colours]
    bodies = [ax.add_patch(Circle((0, 0), BODY_RADIUS, color=c)) for c in colours]
    ticks = [ax.plot([], [], "k-", lw=2)[0] for _ in colours]
    title = ax.set_title("", fontsize=9)
    ax.set_xlim(-w, w), ax.set_ylim(-w, w), ax.set_aspect("equal")

    def draw(t):
        t = min(t, ep.steps)
        for i in range(env.n_agents):
            trails[i].set_data(ep.pos[: t + 1, i, 0], ep.pos[: t + 1, i, 1])
            bodies[i].center = ep.pos[t, i]
            tip = ep.pos[t, i] + 1.5 * BODY_RADIUS * ep.head[t, i]
            ticks[i].set_data([ep.pos[t, i, 0], tip[0]], [ep.pos[t, i, 1], tip[1]])
        title.set_text(f"{label}step {t}/{ep.steps}  return {ep.reward[:t].mean(axis=1).sum():.1f}")
        return trails + bodies + ticks + [title]

    return draw


def save_movie(
    env: FormationChange,
    episodes: list[tuple[str, FormationEpisode]],
    path,
    max_frames: int = 60,
    fps: int = 10,
    writer=None,
) -> None:
    """Every episode in its own panel, side by side, at most ``max_frames`` frames, as a movie
    written by the matplotlib animation ``writer`` class (default ``PillowWriter``: a GIF)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    fig = Figure(figsize=(5 * len(episodes), 5))
    axes = fig.subplots(1, len(episodes), squeeze=False)
    draws = [_panel(ax, env, ep, label) for ax, (label, ep) in zip(axes[0], episodes)]
    steps = max(ep.steps for _, ep in episodes)
    frames = np.unique(np.linspace(0, steps, min(max_frames, steps + 1)).round().astype(int))
    animation = FuncAnimation(fig, lambda t: sum((d(t) for d in draws), []), frames=frames)
    animation.save(str(path), writer=(writer or PillowWriter)(fps=fps))


def save_strip(
    env: FormationChange, episodes: list[tuple[str, FormationEpisode]], path, frames: int
) -> None:
    """``frames`` still frames of each episode, evenly spaced from its start to its end, one row per
    episode, as one image at ``path``."""
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    fig = Figure(figsize=(2.4 * frames, 2.6 * len(episodes)))
    axes = fig.subplots(len(episodes), frames, squeeze=False)
    for row, (label, ep) in zip(axes, episodes):
        for ax, t in zip(row, np.linspace(0, ep.steps, frames).round().astype(int)):
            _panel(ax, env, ep)(int(t))
            ax.title.set_fontsize(7)
            ax.set_xticks([]), ax.set_yticks([])
        row[0].set_ylabel(label.rstrip(": "), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def render_episode(
    env: FormationChange,
    env_params,
    policy,
    key,
    path,
    steps: int | None = None,
    max_frames: int = 60,
    fps: int = 10,
    policy_carry=None,
):
    """Roll one episode with ``policy(key, obs[n, 8]) -> actions[n, 2]`` (or a recurrent policy
    with its ``policy_carry``, see ``rollout``) and save it as a GIF at ``path``; returns the
    episode's rewards ``[steps, n]`` (numpy)."""
    ep = episode(env, env_params, policy, key, steps, policy_carry)
    save_movie(env, [("", ep)], path, max_frames, fps)
    return ep.reward
