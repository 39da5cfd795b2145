"""Where a formation control step's time goes in MJX, and what each physics setting buys.

**Stages.** One control step is ``substeps`` (5) calls of ``mjx.step`` on the env's model (4
e-puck robots, a 64 x 64 heightfield of peak height 2 cm with walls and columns). Each row times
``jit(scan(vmap(stage)))`` over ``N`` copies, where a stage is ``mjx.step`` cut short: kinematics
and mass matrix (``kinematics, com_pos, crb, factor_m``), then adding ``collision``, then the
constraint rows (``make_constraint, transmission``: all of ``fwd_position``), then velocity,
actuation and the unconstrained acceleration, then the constraint solve (``forward``), then the
implicit integration (``step``). Differences between rows are each part's share. The joint
positions move a little every iteration so that XLA cannot hoist a stage out of the loop, and the
``forward`` row carries the solver's warm start from step to step as ``mjx.step`` does.

**Variants.** The whole ``FormationChange.step`` (observations, rewards, metrics included) with
one setting changed at a time, at the same simulated time per control step (0.05 s), in one
compiled ``scan`` of random wheel speeds over ``N`` envs: three in four on 4 cm random terrain,
one in four on flat ground driving straight ahead for its first 20 steps. Each variant is timed
``repeats`` times, the variants interleaved so that all of them see the same machine load; the
same call checks the physics the env's tests check: no NaN, no robot tipped (``env.upright`` below
``TIPPED_UP_Z``), every axle within 1 cm of a wheel radius above the ground, and the flat envs'
robots covering at least 80 % of the ideal 20-step straight-line distance (median). C MuJoCo steps
the same variant model one env at a time (``mj_step`` in a Python loop) between the timed MJX calls.

    python benchmarks/mjx_profile.py [--quick] [--out PATH] [--skip-stages] [--variants NAME ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script
from mjx_throughput import CRunner, rate

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "mjx_profile.json"

# one setting changed at a time; a control step stays 0.05 s of simulated time
VARIANTS = {
    "default": {},
    "max_contact_points=16": {"max_contact_points": 16},
    "max_contact_points=12": {"max_contact_points": 12},
    "ls_iterations=4": {"ls_iterations": 4},
    "solver_iterations=2": {"solver_iterations": 2},
    "CG solver": {"solver": "CG"},
    "4 substeps of 12.5 ms": {"substeps": 4, "timestep": 0.0125},
    "2 substeps of 25 ms": {"substeps": 2, "timestep": 0.025},
}
FULL = dict(
    stage_envs=64,
    stage_steps=20,
    envs=64,
    steps=100,
    repeats=3,
    c_steps=200,
    variants=(
        "default",
        "max_contact_points=16",
        "max_contact_points=12",
        "solver_iterations=2",
        "CG solver",
        "2 substeps of 25 ms",
    ),
)
QUICK = dict(
    stage_envs=4,
    stage_steps=2,
    envs=8,
    steps=24,
    repeats=2,
    c_steps=20,
    variants=("default", "max_contact_points=16"),
)
FLAT_STEPS = 20  # the flat envs drive straight for this many control steps
# axle height above the bilinear terrain minus a wheel radius: MJX's contact surface is the
# heightfield's triangles, a few mm off the bilinear one on 4 cm terrain; sinking or
# riding up is centimetres
MAX_GAP_ERROR = 0.01
ROUGH_CM = 4.0


def _stage_fns():
    from mujoco import mjx

    def kinematics(m, d):
        for f in (mjx.kinematics, mjx.com_pos, mjx.crb, mjx.factor_m):
            d = f(m, d)
        return d

    def collision(m, d):
        return mjx.collision(m, kinematics(m, d))

    def position(m, d):
        return mjx.fwd_position(m, d)

    def unconstrained(m, d):
        d = mjx.fwd_position(m, d)
        for f in (mjx.fwd_velocity, mjx.fwd_actuation, mjx.fwd_acceleration):
            d = f(m, d)
        return d

    def forward(m, d):  # with the warm start mjx.step leaves for the next step's solver
        d = mjx.forward(m, d)
        return d.replace(qacc_warmstart=d.qacc)

    return {
        "kinematics, mass matrix": kinematics,
        "+ collision": collision,
        "+ constraint rows (fwd_position)": position,
        "+ velocity, actuation, smooth acceleration": unconstrained,
        "+ constraint solve (forward)": forward,
        "+ integration (step)": mjx.step,
    }


def profile_stages(cfg) -> list[dict]:
    """Time each cumulative stage of ``mjx.step`` per control step (``substeps`` calls)."""
    from mujoco import mjx

    from envs.formation import FormationChange, make_params

    env = FormationChange()
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), make_params(2.0, terrain_seed=0))
    mj_model = env.mj_model
    env.load_episode(mj_model, state.terrain, state.obstacles)
    model = mjx.put_model(mj_model)
    n, steps = cfg["stage_envs"], cfg["stage_steps"]
    d0 = mjx.make_data(model).replace(qpos=state.qpos)
    d0 = mjx.forward(model, d0)  # contacts and warm start as a running sim has them
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), d0)
    rows = []
    for name, fn in _stage_fns().items():

        def run(m, d, fn=fn):
            def body(d, i):
                d = d.replace(qpos=d.qpos + 1e-7 * i.astype(d.qpos.dtype))  # not loop-invariant
                return jax.vmap(fn, in_axes=(None, 0))(m, d), None

            d, _ = jax.lax.scan(body, d, jnp.arange(steps * env.substeps))
            # every float the stage wrote is an output, so XLA keeps all of the stage's work
            return sum(
                jnp.sum(x)
                for x in jax.tree_util.tree_leaves(d)
                if jnp.issubdtype(x.dtype, jnp.floating)
            )

        t = time.perf_counter()
        compiled = jax.jit(run).lower(model, data).compile()
        compile_s = time.perf_counter() - t
        jax.block_until_ready(compiled(model, data))
        times = []
        for _ in range(cfg["repeats"]):
            t = time.perf_counter()
            jax.block_until_ready(compiled(model, data))
            times.append(time.perf_counter() - t)
        per_step_ms = 1e3 * statistics.median(times) / (n * steps)
        rows.append(
            {
                "stage": name,
                "ms_per_control_step_per_env": per_step_ms,
                "call_s": times,
                "compile_s": compile_s,
            }
        )
        print(f"  {name}: {per_step_ms:.3f} ms per env and control step", flush=True)
    return rows


class VariantRunner:
    """One variant's compiled rollout (timed) and its physics checks."""

    def __init__(self, name: str, overrides: dict, cfg: dict):
        from envs.formation import (
            MAX_WHEEL_SPEED,
            QPOS_PER_ROBOT,
            TIPPED_UP_Z,
            WHEEL_RADIUS,
            FormationChange,
            FormationParams,
        )

        self.name, self.overrides = name, overrides
        env = self.env = FormationChange(**overrides)
        n, steps = cfg["envs"], cfg["steps"]
        n_flat = max(1, n // 4)
        flat = jnp.arange(n) < n_flat
        params = FormationParams(
            noise=jnp.where(flat, 0.0, ROUGH_CM), terrain_seed=jnp.full((n,), -1, jnp.int32)
        )
        _, states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n), params)

        def rollout(key, states):
            start = jax.vmap(env.positions)(states)
            heading = jax.vmap(env.headings)(states)

            def body(carry, xs):
                s, k = carry, xs[0]
                t = xs[1]
                k_a, k_s = jax.random.split(k)
                actions = jax.random.uniform(k_a, (n, env.n_agents, 2), minval=-1.0, maxval=1.0)
                straight = flat[:, None, None] & (t < FLAT_STEPS)
                actions = jnp.where(straight, 1.0, actions)
                obs, s, reward, *_ = jax.vmap(env.step)(
                    jax.random.split(k_s, n), s, actions, params
                )
                q = s.qpos.reshape(n, env.n_agents, QPOS_PER_ROBOT)
                up = jax.vmap(env.upright)(s)
                gap = q[..., 2] - jax.vmap(env.ground_height)(s.terrain, q[..., :2]) - WHEEL_RADIUS
                ok = jnp.isfinite(obs).all() & jnp.isfinite(reward).all()
                along = jnp.sum(
                    (jax.vmap(env.positions)(s) - start) * heading, axis=-1
                )  # [n, agents]
                return s, (ok, up.min(), jnp.abs(gap).max(), along[:n_flat])

            keys = jax.random.split(key, steps)
            s, (ok, up, gap, along) = jax.lax.scan(body, states, (keys, jnp.arange(steps)))
            return s, ok.all(), up.min(), gap.max(), along[min(FLAT_STEPS, steps) - 1]

        self.key, self.states = jax.random.PRNGKey(1), states
        t = time.perf_counter()
        self.compiled = jax.jit(rollout).lower(self.key, states).compile()
        self.compile_s = time.perf_counter() - t
        out = jax.block_until_ready(self.compiled(self.key, states))  # warm-up, and the checks
        _, ok, up, gap, along = out
        ideal = min(FLAT_STEPS, steps) * 0.05 * MAX_WHEEL_SPEED * WHEEL_RADIUS  # 0.129 m/s for 1 s
        self.checks = {
            "finite": bool(ok),
            "min_up_z": float(up),
            "max_axle_gap_error_m": float(gap),
            "flat_straight_fraction_of_ideal": float(np.median(np.asarray(along)) / ideal),
        }
        self.checks["pass"] = (
            bool(ok)
            and float(up) > TIPPED_UP_Z
            and float(gap) < MAX_GAP_ERROR
            and self.checks["flat_straight_fraction_of_ideal"] > 0.8
        )
        self.control_steps = n * steps
        self.times: list[float] = []
        mj = env.mj_model
        env.load_episode(mj, states.terrain[-1], states.obstacles[-1])
        self.c = CRunner(mj, np.asarray(states.qpos[-1]), env.substeps)
        self.c.time_once(cfg["c_steps"])  # warm-up
        self.c.rates.clear()

    def time_once(self, c_steps: int) -> None:
        self.c.time_once(c_steps)
        t = time.perf_counter()
        jax.block_until_ready(self.compiled(self.key, self.states))
        self.times.append(time.perf_counter() - t)

    def result(self) -> dict:
        med = statistics.median(self.times)
        c = statistics.median(self.c.rates)
        return {
            "variant": self.name,
            "overrides": self.overrides,
            "steps_per_s": self.control_steps / med,
            "c_steps_per_s": c,
            "ratio_mjx_over_c": self.control_steps / med / c,
            "call_s": self.times,
            "c_rates": self.c.rates,
            "compile_s": self.compile_s,
            "checks": self.checks,
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="tiny batches and two variants (a smoke run)"
    )
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    ap.add_argument("--skip-stages", action="store_true", help="time the variants only")
    ap.add_argument(
        "--variants",
        nargs="+",
        choices=tuple(VARIANTS),
        default=None,
        help="these variants only (the first is the baseline of the speed-ups)",
    )
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.variants:
        cfg["variants"] = tuple(args.variants)
    info = machine()
    print_machine(info)
    import mujoco

    print(
        f"mode: {'quick' if args.quick else 'full'}; mujoco {mujoco.__version__}; {cfg}", flush=True
    )
    stages = []
    if not args.skip_stages:
        print(
            f"stages of mjx.step, {cfg['stage_envs']} envs x {cfg['stage_steps']} control steps:",
            flush=True,
        )
        stages = profile_stages(cfg)
    print(f"variants, {cfg['envs']} envs x {cfg['steps']} control steps (compiling):", flush=True)
    runners = []
    for name in cfg["variants"]:
        runners.append(VariantRunner(name, VARIANTS[name], cfg))
        print(
            f"  {name}: compiled in {runners[-1].compile_s:.0f} s, checks {runners[-1].checks}",
            flush=True,
        )
    for _ in range(cfg["repeats"]):  # interleaved, so every variant sees the same load
        for r in runners:
            r.time_once(cfg["c_steps"])
    results = [r.result() for r in runners]
    base = results[0]["steps_per_s"]
    for r in results:
        r["speedup_over_default"] = r["steps_per_s"] / base

    if stages:
        total = stages[-1]["ms_per_control_step_per_env"]
        prev = 0.0
        rows = []
        for s in stages:
            part = s["ms_per_control_step_per_env"] - prev
            prev = s["ms_per_control_step_per_env"]
            s["part_ms"], s["part_share"] = part, part / total
            rows.append(
                [
                    s["stage"],
                    f"{s['ms_per_control_step_per_env']:.3f}",
                    f"{part:.3f}",
                    f"{part / total:.0%}",
                ]
            )
        print(
            "\nmjx.step cut short (ms per env and control step, cumulative; the part each stage "
            "adds)"
        )
        print(table(["stage", "cumulative ms", "part ms", "share"], rows))
    print("\nvariants (control steps/s, all envs together; C MuJoCo: one env of the same model)")
    print(
        table(
            [
                "variant",
                "MJX steps/s",
                "x default",
                "C steps/s",
                "MJX/C",
                "physics checks",
                "compile s",
            ],
            [
                [
                    r["variant"],
                    rate(r["steps_per_s"]),
                    f"{r['speedup_over_default']:.2f}",
                    rate(r["c_steps_per_s"]),
                    f"{r['ratio_mjx_over_c']:.2f}",
                    "pass" if r["checks"]["pass"] else "FAIL",
                    f"{r['compile_s']:.0f}",
                ]
                for r in results
            ],
        )
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "mjx_profile",
                "quick": args.quick,
                "machine": info,
                "mujoco": mujoco.__version__,
                "config": {**cfg, "variants": list(cfg["variants"])},
                "stages": stages,
                "results": results,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
