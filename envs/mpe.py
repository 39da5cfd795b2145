"""MPE-style particle tasks: cooperative navigation and predator-prey (supplement §4.1), with the
supplement's five discrete moves or (``actions=continuous``) a velocity in [-1, 1]^2.

One particle world serves both tasks. A square arena ``[-half_width, half_width]^2`` centred on the
origin, so that its symmetries (D4, with the C4 subgroup) are linear maps of positions. Actions
``stay, up, down, left, right`` displace an agent by ``step_size`` (5) units. After every move,
Gaussian noise of mean ``noise_mean`` and variance ``noise_var`` is added to each coordinate of
each moving particle (the supplement's "noise intensity" ``m`` sets both to ``m``); a non-zero mean
is a slope that breaks the symmetry, a zero mean with a non-zero variance only roughens the ground
and keeps the transition distribution symmetric. Walls clip positions so that a particle stays
inside the arena; obstacles push a particle that enters one back onto its rim. Both rules commute
with every element of D4. Agent-agent overlaps are counted as collisions, not resolved.

Observations are in the arena frame (supplement §9: the agent's own frame would make every
feature invariant): own position, then offsets to the other entities, all 2-D vectors. The global
state holds every position and the fraction of the episode elapsed.

Units: positions and distances are in the supplement's units (a move is 5 units); the arena is 50
units wide.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Box, Discrete, Environment, stack_params
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group, Invariant, Vec2, build_group, planar_group

# stay, up, down, left, right (supplement §4.1)
MPE_MOVES = np.array([[0, 0], [0, 1], [0, -1], [-1, 0], [1, 0]], dtype=np.int64)


@struct.dataclass
class MPEParams:
    noise_mean: jax.Array  # mean added to each coordinate of each move
    noise_var: jax.Array  # variance of the same noise


def make_params(
    noise: float = 0.0, noise_mean: float | None = None, noise_var: float | None = None
) -> MPEParams:
    """``noise`` is the supplement's intensity ``m`` (mean = variance = m); either part
    may be set apart."""
    mean = noise if noise_mean is None else noise_mean
    var = noise if noise_var is None else noise_var
    if noise < 0:
        raise ConfigError(f"MPE noise intensity must be >= 0, got {noise}")
    if var < 0:
        raise ConfigError(f"MPE noise variance must be >= 0, got {var}")
    return MPEParams(
        noise_mean=jnp.asarray(mean, jnp.float32), noise_var=jnp.asarray(var, jnp.float32)
    )


def gaussian(key, shape) -> jax.Array:
    """Standard normal draws of ``shape`` by the Box-Muller transform: two uniforms give two
    independent normals with one log, one square root, a sine and a cosine. On the CPU this is
    1.8x faster than ``jax.random.normal`` (an inverse error function per draw), the largest
    part of an MPE step (docs/design.md §14); the law is the same, the draws for a key differ."""
    size = math.prod(shape)
    u = jax.random.uniform(key, (2, -(-size // 2)), minval=jnp.finfo(jnp.float32).tiny, maxval=1.0)
    radius, angle = jnp.sqrt(-2.0 * jnp.log(u[0])), 2.0 * jnp.pi * u[1]
    return jnp.concatenate([radius * jnp.cos(angle), radius * jnp.sin(angle)])[:size].reshape(shape)


def grid_points(key, n: int) -> jax.Array:
    """``[n, 2]`` points drawn uniformly from a grid of ``2^16`` levels per axis in ``(-1, 1)``,
    both coordinates of a point from one 32-bit word: half the hashing of ``jax.random.uniform(key,
    (n, 2))``, which dominates a reset on the CPU (docs/design.md §14). The levels
    ``(k + 1/2) / 2^15 - 1`` are closed under negation and the two axes are alike, so a draw is
    exactly as likely as its image under every element of D4."""
    word = jax.random.bits(key, (n,), jnp.uint32)
    levels = jnp.stack([word >> 16, word & 0xFFFF], axis=-1).astype(jnp.float32)
    return (levels + 0.5) / 32768.0 - 1.0


@dataclasses.dataclass(frozen=True)
class ParticleWorld(Environment):
    """What both tasks share: moves, noise, walls, obstacles, layouts, group, state transforms."""

    n_agents: int = 3
    max_steps: int = 25
    half_width: float = 25.0
    step_size: float = 5.0
    agent_radius: float = 2.5
    noise: float = 0.0
    noise_mean: float | None = None
    noise_var: float | None = None
    group_name: str = "d4"
    continuous: bool = False  # actions: a velocity in [-1, 1]^2 (x step_size) instead of 5 moves

    moves = MPE_MOVES
    # names of the state fields that hold 2-D positions or velocities (rotated by transform_state)
    vector_fields: tuple = ()

    def __post_init__(self):
        if getattr(self, "obstacle_limit", 1.0) <= 0:
            raise ConfigError(
                "obstacles do not fit: half_width must exceed obstacle_radius + 2 * particle radius"
            )
        if self.n_agents < 1:
            raise ConfigError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.half_width <= 2 * self.agent_radius:
            raise ConfigError("half_width must exceed twice the agent radius")
        planar_group(self.group_name)
        make_params(self.noise, self.noise_mean, self.noise_var)

    @property
    def action_space(self) -> Discrete | Box:
        return Box(-1.0, 1.0, (2,)) if self.continuous else Discrete(len(MPE_MOVES))

    @functools.cache  # noqa: B019 (envs are frozen, hashable dataclasses kept for the process)
    def group(self, name: str | None = None) -> Group:
        """Discrete moves are permuted by the group; a continuous velocity turns with the arena."""
        if not self.continuous:
            return super().group(name)
        return build_group(
            name or self.group_name,
            self.obs_layout(),
            self.state_layout(),
            lambda rot: rot,
            self.obs_dim,
            self.state_dim,
            discrete=False,
        )

    def default_params(self) -> MPEParams:
        return make_params(self.noise, self.noise_mean, self.noise_var)

    noise_levels = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)
    param_fields = ("noise", "noise_mean", "noise_var")

    def noise_sweeps(self, levels):
        return [
            ("mean = variance = m (a slope)", self, stack_params([make_params(m) for m in levels])),
            (
                "zero mean, variance = m (rough, flat)",
                self,
                stack_params([make_params(0.0, 0.0, m) for m in levels]),
            ),
        ]

    # ------------------------------------------------------------------ layouts and group
    def entity_names(self) -> list[str]:
        """Names of the entities whose offsets each agent observes, in observation order."""
        raise NotImplementedError

    def state_vectors(self) -> list[str]:
        raise NotImplementedError

    @property
    def obs_dim(self) -> int:
        return 2 + 2 * len(self.entity_names())

    @property
    def state_dim(self) -> int:
        return 2 * len(self.state_vectors()) + 1

    def obs_layout(self):
        return [Vec2("own_position")] + [Vec2(n) for n in self.entity_names()]

    def state_layout(self):
        return [Vec2(n) for n in self.state_vectors()] + [Invariant("time", 1)]

    def transform_state(self, state, group: Group, g):
        rot = group.vec[g]
        return state.replace(**{f: getattr(state, f) @ rot.T for f in self.vector_fields})

    # ------------------------------------------------------------------ shared physics
    def sample_positions(self, key, n: int, radius: float):
        lim = self.half_width - radius
        return jax.random.uniform(key, (n, 2), minval=-lim, maxval=lim)

    def noisy(self, key, delta, params: MPEParams):
        """A displacement plus the Gaussian ground noise on each coordinate. Without variance the
        draw is skipped (it would be multiplied by zero); when the params are shared by a batch of
        envs this ``cond`` stays a branch (under a vmap over params it is a select of both)."""
        eps = jax.lax.cond(
            params.noise_var > 0, lambda: gaussian(key, delta.shape), lambda: jnp.zeros(delta.shape)
        )
        return delta + params.noise_mean + jnp.sqrt(params.noise_var) * eps

    def clip_to_walls(self, pos, radius: float):
        lim = self.half_width - radius
        return jnp.clip(pos, -lim, lim)

    @staticmethod
    def push_out(pos, centres, reach):
        """Move points that lie within ``reach`` of an obstacle centre onto that rim."""
        for j in range(centres.shape[0]):
            d = pos - centres[j]
            dist = jnp.linalg.norm(d, axis=-1, keepdims=True)
            inside = dist < reach
            safe = jnp.where(dist > 1e-6, d / jnp.maximum(dist, 1e-6), jnp.zeros_like(d))
            pos = jnp.where(inside, centres[j] + safe * reach, pos)
        return pos

    def agent_moves(self, actions):
        if self.continuous:
            return jnp.clip(actions, -1.0, 1.0) * self.step_size
        return jnp.asarray(MPE_MOVES, jnp.float32)[actions] * self.step_size

    def offsets(self, origin, others):
        """``[k, 2]`` offsets from one agent to ``others``."""
        return others - origin

    def time_feature(self, t):
        return (t / self.max_steps).astype(jnp.float32)[None]

    def pairwise_collisions(self, pos):
        """Number of agent pairs closer than two radii."""
        d = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1)
        close = (d < 2 * self.agent_radius) & ~jnp.eye(pos.shape[0], dtype=bool)
        return close.sum() / 2

    def finish(self, state, t, reward, terminated, metrics):
        truncated = jnp.logical_and(t >= self.max_steps, ~terminated)
        return (
            self.observe(state),
            state,
            jnp.full((self.n_agents,), reward, jnp.float32),
            terminated,
            truncated,
            {"metrics": metrics},
        )


# ----------------------------------------------------------------------------------------------
# Cooperative navigation
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class NavState:
    agents: jax.Array  # (n_agents, 2)
    landmarks: jax.Array  # (n_landmarks, 2)
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class CooperativeNavigation(ParticleWorld):
    """N agents cover N landmarks.

    Team reward per step: ``-(sum over landmarks of the distance to the nearest agent) / 10`` (a
    tenth so that a per-step reward stays of order one in 5-unit moves) minus
    ``collision_penalty`` per colliding agent pair. A landmark is covered when an agent is within
    ``cover_radius`` of it. Metrics: ``landmarks_covered`` (at the last step of an episode) and
    ``collisions`` (pairs summed over the episode).
    """

    n_landmarks: int = 3
    collision_penalty: float = 1.0
    cover_radius: float = 5.0
    vector_fields: tuple = ("agents", "landmarks")

    metric_names = ("landmarks_covered", "collisions")
    task_metric = "landmarks_covered"

    def metric_bounds(self):
        return {"landmarks_covered": (0, self.n_landmarks), "collisions": (0, None)}

    def entity_names(self):
        return [f"landmark{j}" for j in range(self.n_landmarks)] + [
            f"other{j}" for j in range(self.n_agents - 1)
        ]

    def state_vectors(self):
        return [f"agent{j}" for j in range(self.n_agents)] + [
            f"landmark{j}" for j in range(self.n_landmarks)
        ]

    def reset(self, key, params):
        k_a, k_l = jax.random.split(key)
        state = NavState(
            agents=self.sample_positions(k_a, self.n_agents, self.agent_radius),
            landmarks=self.sample_positions(k_l, self.n_landmarks, self.agent_radius),
            t=jnp.zeros((), jnp.int32),
        )
        return self.observe(state), state

    def step(self, key, state: NavState, actions, params: MPEParams):
        agents = self.clip_to_walls(
            state.agents + self.noisy(key, self.agent_moves(actions), params), self.agent_radius
        )
        dist = jnp.linalg.norm(state.landmarks[:, None] - agents[None], axis=-1)  # [L, N]
        nearest = dist.min(axis=1)
        collisions = self.pairwise_collisions(agents)
        reward = -nearest.sum() / 10.0 - self.collision_penalty * collisions
        t = state.t + 1
        new = NavState(agents=agents, landmarks=state.landmarks, t=t)
        last = t >= self.max_steps
        metrics = {
            "landmarks_covered": jnp.where(last, (nearest < self.cover_radius).sum(), 0).astype(
                jnp.float32
            ),
            "collisions": collisions.astype(jnp.float32),
        }
        return self.finish(new, t, reward, jnp.zeros((), bool), metrics)

    def observe(self, state: NavState):
        others_idx = np.array(
            [[j for j in range(self.n_agents) if j != i] for i in range(self.n_agents)],
            dtype=np.int32,
        )

        def one(me, oth):
            return jnp.concatenate(
                [
                    me,
                    self.offsets(me, state.landmarks).reshape(-1),
                    self.offsets(me, state.agents[oth]).reshape(-1),
                ]
            )

        return jax.vmap(one)(state.agents, jnp.asarray(others_idx).reshape(self.n_agents, -1))

    def global_state(self, state: NavState):
        return jnp.concatenate(
            [state.agents.reshape(-1), state.landmarks.reshape(-1), self.time_feature(state.t)]
        )


# ----------------------------------------------------------------------------------------------
# Predator-prey
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class PreyState:
    agents: jax.Array  # predators (n_agents, 2)
    prey: jax.Array  # (2,)
    prey_velocity: jax.Array  # (2,) last displacement of the prey
    obstacles: jax.Array  # (n_obstacles, 2)
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class PredatorPrey(ParticleWorld):
    """Learning predators chase one faster prey that runs a fixed escape heuristic.

    Obstacles are drawn far enough from the walls and from each other (``sample_obstacles``)
    that pushing a particle out of one never puts it outside the arena or into another.

    The prey moves ``prey_speed`` units per step along ``sum_j (p - q_j) / |p - q_j|^2`` over the
    predators ``q_j`` (away from them, the nearest weighing most), normalised; ground noise, walls
    and obstacles act on it as on the predators. The heuristic is a function of positions only, so
    it commutes with the arena's symmetries and the task stays cooperative for the learners.
    Every predator touching the prey (centres closer than the two radii) adds ``touch_reward`` to
    the team reward of that step. Metric: ``touches`` (summed over the episode).
    """

    n_obstacles: int = 2
    obstacle_radius: float = 4.0
    prey_radius: float = 2.5
    prey_speed: float = 6.5
    touch_reward: float = 1.0
    obstacle_candidates: int = (
        16  # draws per later obstacle (default arena: all 16 too close ~6e-8)
    )
    vector_fields: tuple = ("agents", "prey", "prey_velocity", "obstacles")

    metric_names = ("touches",)

    def metric_bounds(self):
        return {"touches": (0, None)}

    task_metric = "touches"

    def entity_names(self):
        return (
            ["prey", "prey_velocity"]
            + [f"other{j}" for j in range(self.n_agents - 1)]
            + [f"obstacle{j}" for j in range(self.n_obstacles)]
        )

    def state_vectors(self):
        return (
            [f"predator{j}" for j in range(self.n_agents)]
            + ["prey", "prey_velocity"]
            + [f"obstacle{j}" for j in range(self.n_obstacles)]
        )

    def _keep_out(self, pos, obstacles, radius):
        return self.push_out(pos, obstacles, self.obstacle_radius + radius)

    @property
    def obstacle_limit(self) -> float:
        """Obstacle centres stay this far inside: a particle pushed onto a rim
        stays in the arena."""
        return self.half_width - self.obstacle_radius - 2 * max(self.agent_radius, self.prey_radius)

    @property
    def obstacle_draws(self) -> int:
        """Candidate centres a reset draws: one for the first obstacle, ``obstacle_candidates``
        for each later one."""
        return 1 + (self.n_obstacles - 1) * self.obstacle_candidates if self.n_obstacles else 0

    def place_obstacles(self, draws):
        """Obstacle centres from ``draws`` (``[obstacle_draws, 2]`` points in the obstacle area):
        the first draw, then for each later obstacle the first of its ``obstacle_candidates`` draws
        far enough from the ones before it (``2 * (obstacle_radius + largest particle radius)``), so
        that a push out of one obstacle cannot land in another. The rule depends on distances only,
        so a transformed layout is as likely as the original."""
        sep = 2 * (self.obstacle_radius + max(self.agent_radius, self.prey_radius))
        placed = draws[:1]
        for j in range(1, self.n_obstacles):
            cand = draws[1 + (j - 1) * self.obstacle_candidates : 1 + j * self.obstacle_candidates]
            ok = (jnp.linalg.norm(cand[:, None] - placed[None], axis=-1) >= sep).all(axis=1)
            pick = jnp.where(ok.any(), jnp.argmax(ok), self.obstacle_candidates - 1)
            placed = jnp.concatenate([placed, cand[pick][None]])
        return placed

    def reset(self, key, params):
        """Obstacles, then predators and prey uniform in the arena and pushed out of the obstacles;
        every position from one ``grid_points`` draw."""
        n_o = self.obstacle_draws
        points = grid_points(key, n_o + self.n_agents + 1)
        obstacles = self.place_obstacles(points[:n_o] * self.obstacle_limit).reshape(
            self.n_obstacles, 2
        )
        agents = points[n_o : n_o + self.n_agents] * (self.half_width - self.agent_radius)
        agents = self._keep_out(agents, obstacles, self.agent_radius)
        prey = self._keep_out(
            points[-1:] * (self.half_width - self.prey_radius), obstacles, self.prey_radius
        )[0]
        state = PreyState(
            agents=agents,
            prey=prey,
            prey_velocity=jnp.zeros(2),
            obstacles=obstacles,
            t=jnp.zeros((), jnp.int32),
        )
        return self.observe(state), state

    def escape_direction(self, prey, predators):
        d = prey - predators
        w = d / jnp.maximum(jnp.sum(d * d, axis=-1, keepdims=True), 1e-6)
        v = w.sum(axis=0)
        norm = jnp.linalg.norm(v)
        return jnp.where(norm > 1e-6, v / jnp.maximum(norm, 1e-6), jnp.zeros(2))

    def step(self, key, state: PreyState, actions, params: MPEParams):
        escape = self.prey_speed * self.escape_direction(state.prey, state.agents)
        moves = self.noisy(
            key, jnp.concatenate([self.agent_moves(actions), escape[None]]), params
        )  # one draw
        agents = self.clip_to_walls(state.agents + moves[:-1], self.agent_radius)
        agents = self._keep_out(agents, state.obstacles, self.agent_radius)
        prey = self.clip_to_walls(state.prey + moves[-1], self.prey_radius)
        prey = self._keep_out(prey[None], state.obstacles, self.prey_radius)[0]
        touching = jnp.linalg.norm(agents - prey, axis=-1) < self.agent_radius + self.prey_radius
        touches = touching.sum()
        reward = self.touch_reward * touches
        t = state.t + 1
        new = PreyState(
            agents=agents,
            prey=prey,
            prey_velocity=prey - state.prey,
            obstacles=state.obstacles,
            t=t,
        )
        return self.finish(
            new, t, reward, jnp.zeros((), bool), {"touches": touches.astype(jnp.float32)}
        )

    def observe(self, state: PreyState):
        others_idx = np.array(
            [[j for j in range(self.n_agents) if j != i] for i in range(self.n_agents)],
            dtype=np.int32,
        )

        def one(me, oth):
            return jnp.concatenate(
                [
                    me,
                    state.prey - me,
                    state.prey_velocity,
                    self.offsets(me, state.agents[oth]).reshape(-1),
                    self.offsets(me, state.obstacles).reshape(-1),
                ]
            )

        return jax.vmap(one)(state.agents, jnp.asarray(others_idx).reshape(self.n_agents, -1))

    def global_state(self, state: PreyState):
        return jnp.concatenate(
            [
                state.agents.reshape(-1),
                state.prey,
                state.prey_velocity,
                state.obstacles.reshape(-1),
                self.time_feature(state.t),
            ]
        )


def _mpe_kwargs(n_agents, max_steps, noise, noise_mean, noise_var, group, actions):
    if actions not in ("discrete", "continuous"):
        raise ConfigError(f"actions must be discrete or continuous, got {actions!r}")
    return dict(
        continuous=actions == "continuous",
        n_agents=int(n_agents),
        max_steps=int(max_steps),
        noise=float(noise),
        noise_mean=None if noise_mean is None else float(noise_mean),
        noise_var=None if noise_var is None else float(noise_var),
        group_name=group,
    )


_N, _P = CooperativeNavigation, PredatorPrey  # their field defaults are the options' defaults


def make_cooperative_navigation(
    n_agents: int = _N.n_agents,  # agents
    n_landmarks: int = _N.n_landmarks,  # landmarks to cover
    max_steps: int = _N.max_steps,  # episode length limit
    noise: float = _N.noise,  # intensity m: per-coordinate Gaussian noise, mean m, variance m
    noise_mean: float | None = _N.noise_mean,  # the noise's mean apart (a slope); null: noise
    noise_var: float | None = _N.noise_var,  # the noise's variance apart (roughness); null: noise
    group: str = _N.group_name,  # symmetry group: d4 | c4 | c2 | trivial
    actions: str = "discrete",  # discrete (5 moves) | continuous (a velocity in [-1, 1]^2)
) -> CooperativeNavigation:
    """``env=cooperative_navigation``: ``noise`` is the intensity m, Gaussian noise of mean m and
    variance m on each coordinate (``noise_mean`` / ``noise_var`` set one apart: a slope or only
    roughness); ``group`` d4 | c4 | c2 | trivial; ``actions`` discrete (5 moves) or continuous (a
    velocity in [-1, 1]^2)."""
    return CooperativeNavigation(
        n_landmarks=int(n_landmarks),
        **_mpe_kwargs(n_agents, max_steps, noise, noise_mean, noise_var, group, actions),
    )


def make_predator_prey(
    n_agents: int = _P.n_agents,  # learning predators
    n_obstacles: int = _P.n_obstacles,  # fixed obstacles
    max_steps: int = _P.max_steps,  # episode length limit
    noise: float = _P.noise,  # intensity m: per-coordinate Gaussian noise, mean m, variance m
    noise_mean: float | None = _P.noise_mean,  # the noise's mean apart (a slope); null: noise
    noise_var: float | None = _P.noise_var,  # the noise's variance apart (roughness); null: noise
    group: str = _P.group_name,  # symmetry group: d4 | c4 | c2 | trivial
    actions: str = "discrete",  # discrete (5 moves) | continuous (a velocity in [-1, 1]^2)
) -> PredatorPrey:
    """``env=predator_prey``: learning predators chase a faster heuristic prey; the options are
    cooperative navigation's."""
    return PredatorPrey(
        n_obstacles=int(n_obstacles),
        **_mpe_kwargs(n_agents, max_steps, noise, noise_mean, noise_var, group, actions),
    )
