"""Drawings of wildlife and MPE episodes for ``python -m pse_jax.render``: one episode of a trained
policy rolled on the device, then drawn on the host with matplotlib as a GIF, a side-by-side GIF
of two policies on the same seeded episode, or a strip of still frames.

The wildlife torus is a grid with the drones (numbered discs) and the poacher (a red star);
the MPE arena shows the agents (numbered discs of their radius), cooperative navigation's
landmarks (crosses) and predator-prey's prey (red) and obstacles (grey). The poacher and the
prey are drawn above the agents that reach them. Formation change has
its own drawing with the terrain (``envs.formation.render``). Any other env (your own:
docs/add_an_env.md) is drawn as each agent's observation at every step, with the return so far.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

DRAWN = ("wildlife", "cooperative_navigation", "predator_prey")


class Episode(NamedTuple):
    states: object  # env states [T + 1] (numpy leaves): the first, then each one reached
    rewards: np.ndarray  # [T] team reward (mean over agents) of each step
    length: int  # T: the steps to the episode's end (its first termination or the time limit)


def episode(env, env_params, act: Callable, carry, key) -> Episode:
    """One episode of ``act(carry, obs[N, d]) -> (carry, env actions)`` from the reset drawn with
    ``key`` (the same key gives the same start for any policy)."""
    from envs.core import AutoReset
    from envs.rollout import reset_envs, rollout

    wrapped = AutoReset(env)

    @jax.jit
    def run(carry, key):
        def policy(carry, k, obs, starts):
            carry, action = act(carry, obs[0])
            return carry, action[None], None

        k_reset, k_run = jax.random.split(key)
        envs = reset_envs(wrapped, k_reset, env_params, 1)
        *_, steps = rollout(
            wrapped, env_params, policy, envs, carry, k_run, env.max_steps, keep_states=True
        )
        one = lambda tree: jax.tree_util.tree_map(lambda x: x[:, 0], tree)  # noqa: E731
        return (
            one(steps.env_state),
            one(steps.next_env_state),
            steps.reward[:, 0].mean(-1),
            steps.done[:, 0],
        )

    acted, reached, reward, done = jax.tree_util.tree_map(np.asarray, run(carry, key))
    length = int(np.argmax(done)) + 1 if done.any() else len(done)
    states = jax.tree_util.tree_map(
        lambda a, r: np.concatenate([a[:length], r[length - 1 : length]]), acted, reached
    )
    return Episode(states=states, rewards=reward[:length], length=length)


def state_at(ep: Episode, t: int):
    return jax.tree_util.tree_map(lambda x: x[min(t, ep.length)], ep.states)


def draw_observations(ax, env, state) -> None:
    """Any env without a drawing of its own: each agent's observation of ``state``, one row per
    agent (the global state in one row where the env has no ``observe``), on a colour scale
    symmetric about 0 that the x label states."""
    try:
        values = np.asarray(env.observe(state), np.float32)
        ylabel = "agent"
    except NotImplementedError:
        values = np.asarray(env.global_state(state), np.float32)[None]
        ylabel = "global state"
    scale = max(float(np.abs(values).max()), 1e-6)
    ax.imshow(
        values, cmap="coolwarm", vmin=-scale, vmax=scale, aspect="auto", interpolation="nearest"
    )
    ax.set_yticks(range(len(values)))
    ax.set_ylabel(ylabel, fontsize=7)
    ax.set_xlabel(f"feature (colour: -{scale:.3g} to {scale:.3g})", fontsize=7)


def draw_state(ax, task: str, env, state) -> None:
    """One state of ``env`` on ``ax``: the task's own drawing where ``task`` is one of ``DRAWN``,
    else its observations (``draw_observations``)."""
    from matplotlib.patches import Circle, Rectangle

    if task not in DRAWN:
        draw_observations(ax, env, state)
        return
    colours = [f"C{i % 10}" for i in range(env.n_agents)]
    ax.set_xticks([]), ax.set_yticks([])
    if task == "wildlife":
        n = env.size
        for k in range(n + 1):
            ax.axhline(k - 0.5, color="0.85", lw=0.8), ax.axvline(k - 0.5, color="0.85", lw=0.8)
        ax.plot(
            *state.poacher[::-1], marker="*", ms=16, color="tab:red", mec="k", zorder=6
        )  # above the drones
        for i, (r, c) in enumerate(np.asarray(state.agents)):
            ax.add_patch(Circle((c, r), 0.35, color=colours[i], zorder=4))
            ax.text(c, r, str(i), ha="center", va="center", color="white", fontsize=8, zorder=5)
        ax.set_xlim(-0.5, n - 0.5), ax.set_ylim(n - 0.5, -0.5)
    else:
        w = env.half_width
        ax.add_patch(Rectangle((-w, -w), 2 * w, 2 * w, fill=False, color="0.4", lw=1.5))
        if task == "cooperative_navigation":
            for x, y in np.asarray(state.landmarks):
                ax.plot(x, y, marker="x", ms=10, mew=2, color="0.3")
        else:
            for o in np.asarray(state.obstacles):
                ax.add_patch(Circle(o, env.obstacle_radius, color="0.6"))
            ax.add_patch(
                Circle(
                    np.asarray(state.prey),
                    env.prey_radius,
                    fc=(0.84, 0.15, 0.16, 0.55),
                    ec="k",
                    zorder=6,
                )
            )
        for i, p in enumerate(np.asarray(state.agents)):
            ax.add_patch(Circle(p, env.agent_radius, color=colours[i], zorder=4))
            ax.text(*p, str(i), ha="center", va="center", color="white", fontsize=7, zorder=5)
        ax.set_xlim(-w, w), ax.set_ylim(-w, w)
    ax.set_aspect("equal")


def _title(label: str, ep: Episode, t: int) -> str:
    return f"{label}step {min(t, ep.length)}/{ep.length}  return {ep.rewards[:t].sum():.2f}"


def save_movie(
    task: str, env, episodes: list[tuple[str, Episode]], path, fps: int = 4, writer=None
) -> None:
    """Every episode in its own panel, frame ``t`` of each side by side, as a movie at ``path``
    written by the matplotlib animation ``writer`` class (default ``PillowWriter``: a GIF)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    fig = Figure(figsize=(3.6 * len(episodes), 3.8))
    axes = fig.subplots(1, len(episodes), squeeze=False)
    frames = max(ep.length for _, ep in episodes) + 1

    def draw(t):
        for ax, (label, ep) in zip(axes[0], episodes):
            ax.clear()
            draw_state(ax, task, env, state_at(ep, t))
            ax.set_title(_title(label, ep, t), fontsize=9)
        return []

    FuncAnimation(fig, draw, frames=frames).save(
        str(path), writer=(writer or PillowWriter)(fps=fps)
    )


def save_strip(task: str, env, episodes: list[tuple[str, Episode]], path, frames: int) -> None:
    """``frames`` still frames of each episode, evenly spaced from its start to its end, one row
    per episode, as one image at ``path``."""
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    fig = Figure(figsize=(1.9 * frames, 2.1 * len(episodes)))
    axes = fig.subplots(len(episodes), frames, squeeze=False)
    for row, (label, ep) in zip(axes, episodes):
        for ax, t in zip(row, np.linspace(0, ep.length, frames).round().astype(int)):
            draw_state(ax, task, env, state_at(ep, t))
            ax.set_title(f"step {t}  return {ep.rewards[:t].sum():.2f}", fontsize=7)
        row[0].set_ylabel(label.rstrip(": "), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def first_frame_equal(a: Episode, b: Episode) -> bool:
    """Whether two episodes start from the same state (the same seeded reset)."""
    return all(
        np.array_equal(x[0], y[0])
        for x, y in zip(jax.tree_util.tree_leaves(a.states), jax.tree_util.tree_leaves(b.states))
    )
