"""Wildlife monitoring: drones catch a poacher on a toroidal grid (van der Pol et al., 2021).

Rules (docs/design.md §7). ``n_agents`` agents and one poacher on a ``size x size`` torus. Actions
are stay, up, right, down, left. Agents move first; agents whose target cells coincide are sent
back to where they were (repeated until no two agents share a cell). A capture happens when an
agent stands on the poacher's cell while another agent is orthogonally adjacent to it; the episode
then terminates. Otherwise the poacher moves to a uniformly random neighbour with probability
``poacher_move_prob`` (0.8) and stays otherwise; the episode is truncated after ``max_steps``.

Reward (every agent receives the team sum): ``-0.05`` per step for the team, ``+1`` for each
agent taking part in a capture (the one on the poacher and those adjacent to it).

Noise (supplement section 4.2): at level ``i`` each agent's move slips with probability
``i / 10``: it is pushed one extra cell from the cell it meant to reach, so it lands
"somewhere other than intended" (a push against a move cancels it: intending west and slipping
east leaves the agent where it was). ``slip="drift"`` (default) pushes along the fixed direction
``params.drift`` (east), like a wind or a slope: this breaks the rotation symmetry.
``slip="uniform"`` pushes in a uniformly random direction, which keeps the transition
*distribution* symmetric; it is kept for comparison.

Observation of agent ``i`` (all in the torus frame, wrapped offsets in ``[-(n-1)/2, (n-1)/2]``),
linear in C4 and D4 (the rules are reflection-symmetric too). ``obs="full"`` (default):
  * ``poacher``: offset to the poacher, a 2-D vector;
  * ``others``: offsets to the other agents (in agent-index order), 2-D vectors;
  * ``grid``: an egocentric ``size x size`` image of the torus centred on the agent, two
    channels (poacher, other agents); rotations permute its cells about the centre.
``obs="egocentric"`` (the input of the message-passing networks of supplement §8): the
``others`` offsets, then the egocentric image of the poacher alone (one channel). The agent's
own view shows no other agent; the offsets are what a message-passing network puts on the
edges of the agent graph (relative positions), so that agents coordinate through messages.
Its global state is every agent's observation in agent order, then the time fraction: the
graph a message-passing critic reads.
Global state: agents' and poacher's positions centred on the grid (``p - (n-1)/2``, 2-D vectors),
absolute occupancy images (agents, poacher), and the fraction of the episode elapsed
(invariant). The grid size must be odd so that the quarter turns map cells and wrapped offsets
onto themselves.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Discrete, Environment, stack_params
from pse_jax.errors import ConfigError
from pse_jax.symmetry import MOVES_5, Grid, Group, Invariant, Vec2, planar_group

SLIP_MODES = ("drift", "uniform")
OBS_MODES = ("full", "egocentric")
MAX_NOISE = 9


@struct.dataclass
class WildlifeParams:
    noise: jax.Array  # level 0..9: slip probability noise / 10
    poacher_move_prob: jax.Array
    drift: jax.Array  # (2,) int displacement of a drift slip


@struct.dataclass
class WildlifeNoise:
    slips: jax.Array  # (n_agents,) bool: the move slips
    push_dirs: jax.Array  # (n_agents,) int32 move index of a uniform slip's push (1..4)
    poacher_moves: jax.Array  # bool
    poacher_dir: jax.Array  # int32 move index (1..4)


@struct.dataclass
class WildlifeState:
    agents: jax.Array  # (n_agents, 2) int32 cell coordinates
    poacher: jax.Array  # (2,) int32
    t: jax.Array  # int32 step counter


def distinct_cells(key, num_cells: int, k: int) -> jax.Array:
    """``k`` distinct integers of ``[0, num_cells)`` in uniformly random order: the distribution of
    ``jax.random.choice(key, num_cells, (k,), replace=False)`` (a uniform ordered sample without
    replacement), drawn without its full shuffle of ``num_cells`` elements (which costs a sort per
    reset, docs/design.md §14). The ``j``-th draw is uniform over the ``num_cells - j`` cells not
    yet taken: draw a rank ``r`` among them and step it past the earlier picks
    in ascending order."""
    ranks = jax.random.randint(key, (k,), 0, num_cells - jnp.arange(k))
    picks = []
    for j in range(k):
        cell = ranks[j]
        for taken in jnp.sort(jnp.stack(picks)) if picks else ():
            cell = cell + (cell >= taken)
        picks.append(cell)
    return jnp.stack(picks)


def make_params(noise: float = 0.0, poacher_move_prob: float = 0.8, drift=(1, 0)) -> WildlifeParams:
    if not 0 <= noise <= MAX_NOISE:
        raise ConfigError(f"wildlife noise level must be in [0, {MAX_NOISE}], got {noise}")
    if not 0.0 <= poacher_move_prob <= 1.0:
        raise ConfigError(f"poacher_move_prob must be in [0, 1], got {poacher_move_prob}")
    return WildlifeParams(
        noise=jnp.asarray(noise, jnp.float32),
        poacher_move_prob=jnp.asarray(poacher_move_prob, jnp.float32),
        drift=jnp.asarray(drift, jnp.int32),
    )


@dataclasses.dataclass(frozen=True)
class WildlifeMonitoring(Environment):
    size: int = 7
    n_agents: int = 3
    max_steps: int = 100
    slip: str = "drift"
    noise: float = 0.0
    group_name: str = "c4"
    obs: str = "full"

    metric_names = ("capture",)
    task_metric = "capture"

    def metric_bounds(self):
        return {"capture": (0, 1)}  # a capture ends the episode

    moves = MOVES_5
    noise_levels = tuple(range(MAX_NOISE + 1))
    param_fields = ("noise",)

    def __post_init__(self):
        if self.size < 3 or self.size % 2 == 0:
            raise ConfigError(
                f"wildlife grid size must be odd and >= 3 (C4 acts on its cells), got {self.size}"
            )
        if not 2 <= self.n_agents < self.size * self.size:
            raise ConfigError(f"wildlife needs 2 <= n_agents < size^2, got {self.n_agents}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.slip not in SLIP_MODES:
            raise ConfigError(
                f"unknown slip mode {self.slip!r}: choose one of {', '.join(SLIP_MODES)}"
            )
        if self.obs not in OBS_MODES:
            raise ConfigError(
                f"unknown wildlife observation {self.obs!r}: choose one of {', '.join(OBS_MODES)}"
            )
        make_params(self.noise)  # validates the level
        planar_group(self.group_name)  # validates the name

    # ------------------------------------------------------------------ sizes and layouts
    @property
    def obs_dim(self) -> int:
        return sum(block.dim for block in self.obs_layout())

    @property
    def state_dim(self) -> int:
        return sum(block.dim for block in self.state_layout())

    @property
    def action_space(self) -> Discrete:
        return Discrete(5)

    def obs_layout(self):
        others = [Vec2(f"other{j}") for j in range(self.n_agents - 1)]
        if self.obs == "egocentric":
            return others + [Grid("poacher_view", self.size, channels=1)]
        return [Vec2("poacher")] + others + [Grid("grid", self.size, channels=2)]

    def state_layout(self):
        if self.obs == "egocentric":  # every agent's observation, then the time
            view = self.obs_layout()
            views = [
                dataclasses.replace(b, name=f"agent{i}.{b.name}")
                for i in range(self.n_agents)
                for b in view
            ]
            return views + [Invariant("time", 1)]
        return (
            [Vec2(f"agent{j}") for j in range(self.n_agents)]
            + [Vec2("poacher")]
            + [Grid("occupancy", self.size, channels=2), Invariant("time", 1)]
        )

    def default_params(self) -> WildlifeParams:
        return make_params(self.noise)

    def noise_sweeps(self, levels):
        stacked = stack_params([make_params(level) for level in levels])
        return [
            ("drift slip (breaks C4)", dataclasses.replace(self, slip="drift"), stacked),
            (
                "uniform slip (symmetric in distribution)",
                dataclasses.replace(self, slip="uniform"),
                stacked,
            ),
        ]

    # ------------------------------------------------------------------ dynamics
    def reset(self, key, params):
        n = self.size
        cells = distinct_cells(key, n * n, self.n_agents + 1)
        xy = jnp.stack([cells // n, cells % n], axis=-1).astype(jnp.int32)
        state = WildlifeState(agents=xy[:-1], poacher=xy[-1], t=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def _resolve_collisions(self, old, new):
        def body(_, pos):
            same = jnp.all(pos[:, None, :] == pos[None, :, :], axis=-1)
            clash = (same.sum(axis=1) > 1)[:, None]
            return jnp.where(clash, old, pos)

        return jax.lax.fori_loop(0, self.n_agents, body, new)

    def step(self, key, state: WildlifeState, actions, params: WildlifeParams):
        new_state, reward, terminated, truncated, info = self.transition(
            state, actions, self.sample_noise(key, params), params
        )
        return self.observe(new_state), new_state, reward, terminated, truncated, info

    def sample_noise(self, key, params: WildlifeParams) -> WildlifeNoise:
        """The random part of a step: slips, their directions, the poacher's move."""
        k_slip, k_dir, k_pmove, k_pdir = jax.random.split(key, 4)
        return WildlifeNoise(
            slips=jax.random.uniform(k_slip, (self.n_agents,)) < params.noise / 10.0,
            push_dirs=1 + jax.random.randint(k_dir, (self.n_agents,), 0, 4),
            poacher_moves=jax.random.uniform(k_pmove) < params.poacher_move_prob,
            poacher_dir=1 + jax.random.randint(k_pdir, (), 0, 4),
        )

    def noise_outcomes(self, params: WildlifeParams) -> tuple[WildlifeNoise, jax.Array]:
        """Every outcome of ``sample_noise`` that leads somewhere different, with its probability.

        Used by exact (tabular) computations: ``sum_o p_o f(transition(s, a, o))`` is the exact
        expectation of ``f`` over the next state.
        """
        n = self.n_agents
        p_slip = params.noise / 10.0
        dirs = range(1, 5) if self.slip == "uniform" else (1,)  # a drift slip has one direction
        per_agent = [(False, 1)] + [(True, d) for d in dirs]
        combos = list(itertools.product(per_agent, repeat=n))
        poacher = [(False, 1)] + [(True, d) for d in range(1, 5)]
        slips, push, pmove, pdir, probs = [], [], [], [], []
        for combo in combos:
            for moves_, d in poacher:
                slips.append([c[0] for c in combo])
                push.append([c[1] for c in combo])
                pmove.append(moves_)
                pdir.append(d)
                p_agents = jnp.prod(
                    jnp.asarray([p_slip / len(dirs) if c[0] else 1.0 - p_slip for c in combo])
                )
                p_poacher = (
                    params.poacher_move_prob / 4.0 if moves_ else 1.0 - params.poacher_move_prob
                )
                probs.append(p_agents * p_poacher)
        noise = WildlifeNoise(
            slips=jnp.asarray(slips),
            push_dirs=jnp.asarray(push, jnp.int32),
            poacher_moves=jnp.asarray(pmove),
            poacher_dir=jnp.asarray(pdir, jnp.int32),
        )
        return noise, jnp.stack(probs)

    def transition(
        self, state: WildlifeState, actions, noise: WildlifeNoise, params: WildlifeParams
    ):
        """The step as a deterministic function of the noise:
        ``(state, reward, term, trunc, info)``."""
        n = self.size
        moves = jnp.asarray(MOVES_5, jnp.int32)
        intended = moves[actions]
        if self.slip == "drift":
            push = jnp.broadcast_to(params.drift, intended.shape)
        else:
            push = moves[noise.push_dirs]
        delta = intended + jnp.where(noise.slips[:, None], push, 0)
        proposed = (state.agents + delta) % n
        agents = self._resolve_collisions(state.agents, proposed)

        on_poacher = jnp.all(agents == state.poacher, axis=-1)
        off = (agents - state.poacher + n // 2) % n - n // 2
        adjacent = jnp.abs(off).sum(axis=-1) == 1
        captured = jnp.logical_and(on_poacher.any(), adjacent.any())
        n_capturing = jnp.where(captured, on_poacher.sum() + adjacent.sum(), 0)
        team_reward = -0.05 + n_capturing.astype(jnp.float32)

        pdir = moves[noise.poacher_dir]
        moving = jnp.logical_and(noise.poacher_moves, ~captured)
        poacher = jnp.where(moving, (state.poacher + pdir) % n, state.poacher)

        t = state.t + 1
        new_state = WildlifeState(agents=agents, poacher=poacher, t=t)
        terminated = captured
        truncated = jnp.logical_and(t >= self.max_steps, ~captured)
        reward = jnp.full((self.n_agents,), team_reward, jnp.float32)
        info = {"metrics": {"capture": captured.astype(jnp.float32)}}
        return new_state, reward, terminated, truncated, info

    # ------------------------------------------------------------------ views
    def _wrap(self, d):
        n = self.size
        return (d + n // 2) % n - n // 2

    def _image(self, cells):
        """Occupancy image ``(size*size,)`` of integer cells ``(k, 2)``."""
        n = self.size
        flat = cells[:, 0] * n + cells[:, 1]
        return jnp.zeros((n * n,), jnp.float32).at[flat].add(1.0)

    def observe(self, state: WildlifeState):
        n, c = self.size, self.size // 2
        idx = jnp.arange(self.n_agents)
        others_idx = jnp.stack(
            [jnp.concatenate([idx[:i], idx[i + 1 :]]) for i in range(self.n_agents)]
        )

        def one(i, oth):
            me = state.agents[i]
            poacher = self._wrap(state.poacher - me)
            others = self._wrap(state.agents[oth] - me)
            ego = lambda cells: self._image((cells + c) % n)  # noqa: E731  (centred on the agent)
            offsets = others.reshape(-1).astype(jnp.float32)
            if self.obs == "egocentric":
                return jnp.concatenate([offsets, ego(poacher[None])])
            grid = jnp.concatenate([ego(poacher[None]), ego(others)])
            return jnp.concatenate([poacher.astype(jnp.float32), offsets, grid])

        return jax.vmap(one)(idx, others_idx)

    def global_state(self, state: WildlifeState):
        if self.obs == "egocentric":
            time = (state.t / self.max_steps).astype(jnp.float32)[None]
            return jnp.concatenate([self.observe(state).reshape(-1), time])
        return self.breaking_state(state)

    def breaking_state(self, state: WildlifeState):
        """The absolute state (the full observation mode's global state) under either ``obs``:
        the egocentric view holds only offsets between agents, whose change under independent
        east slips is symmetric in sign, and one-hot poacher images, at one RBF distance for a
        shift of one cell or two, so an MMD on it barely sees a drift (docs/design.md §4)."""
        time = (state.t / self.max_steps).astype(jnp.float32)[None]
        c = (self.size - 1) / 2.0
        centred = jnp.concatenate([state.agents.reshape(-1), state.poacher]).astype(jnp.float32) - c
        images = jnp.concatenate([self._image(state.agents), self._image(state.poacher[None])])
        return jnp.concatenate([centred, images, time])

    def transform_state(self, state: WildlifeState, group: Group, g):
        """Rotate every position about the grid centre by element ``g``."""
        rot = group.vec[g].astype(jnp.int32)
        c2 = self.size - 1  # twice the centre, to stay in integers

        def move(p):
            return ((2 * p - c2) @ rot.T + c2) // 2

        return state.replace(agents=move(state.agents), poacher=move(state.poacher))


_W = WildlifeMonitoring  # its field defaults are the options' defaults


def make_wildlife(
    size: int = _W.size,  # grid side, odd (C4 turns about the centre cell)
    n_agents: int = _W.n_agents,  # drones
    max_steps: int = _W.max_steps,  # episode length limit
    noise: float = _W.noise,  # slip level 0..9: a move slips with probability noise/10
    slip: str = _W.slip,  # drift (east slips: breaks the symmetry) | uniform (symmetric)
    group: str = _W.group_name,  # symmetry group: trivial | c2 | c4 | d4
    obs: str = _W.obs,  # full | egocentric (poacher image + offsets, for alg.network=mpn)
) -> WildlifeMonitoring:
    """``env=wildlife``: ``noise`` is the slip level 0..9 (each move slips with probability
    noise/10); ``slip`` drift (a fixed direction: breaks the symmetry) or uniform (symmetric in
    distribution); ``group`` trivial | c2 | c4 | d4; ``obs`` full | egocentric (the poacher's
    image and the offsets to the other agents only, for message passing)."""
    return WildlifeMonitoring(
        size=int(size),
        n_agents=int(n_agents),
        max_steps=int(max_steps),
        slip=slip,
        noise=float(noise),
        group_name=group,
        obs=obs,
    )
