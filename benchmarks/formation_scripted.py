"""A scripted go-to-goal controller on the formation-change env: how far does driving straight get?

No learning. Every robot runs the unicycle go-to-goal law ``go_to_goal`` on its own observation
(heading ``(cos, sin)`` and the offset to its own goal): inside ``stop_radius`` (0.6 x the env's
``goal_tolerance`` of 5 cm, i.e. 3 cm) both wheels stop; else it turns toward the goal with wheel
speeds ``forward -/+ turn``, ``turn = clip(turn_gain * heading_error, -1, 1)``, and drives with
``forward = max(cos(error), 0) * min(distance / slow_radius, 1)``, clipped to ``[-1, 1]``. It does
not steer around obstacles (heightfield columns) or other robots. The sign convention (right wheel
faster turns the robot counter-clockwise) is checked on the rollout itself: the share of steps with
a clear wheel-speed difference whose yaw change has the expected sign is reported (``sign_check``).

How: ``envs.core.make("formation", max_steps=H_max)``; ``num_envs`` episodes (``vmap`` over envs,
one reset key each) are rolled by a plain ``lax.scan`` over ``env.step`` for exactly one episode of
``H_max`` steps, one ``jax.jit`` compile shared by all terrains (the params are an argument). Each
terrain uses the same reset keys, so flat and rough start from the same robots, goals and
obstacles. Terrains: flat (noise 0) and one fixed rough map (``make_params(noise, terrain_seed)``,
2 cm peak height, map 0: the map of the env's ``noise_sweeps`` and of ``mjx_throughput.py``).

Shorter episodes are prefixes of the ``H_max`` one: the observation carries no time, and the env
uses ``max_steps`` only to flag the last step, so the physics and the controller's actions up to
step ``H`` are those of an episode with ``max_steps = H``. Looser tolerances are evaluated on the
same trajectories (the controller keeps its 3 cm stop radius). Per (terrain, ``H``, tolerance):

* ``formation_rate``: the env's ``formation_reached`` (every robot within the tolerance at the last
  step), computed from the distances at step ``H``; at ``H_max`` and the env's own tolerance it is
  checked to equal the env's metric;
* ``robots_within``: the share of robots within the tolerance at step ``H``; ``final_distance``
  the mean distance to the own goal at step ``H``; ``initial_distance`` the mean at reset;
* time to formation: the first step at which every robot is within the tolerance; ``ever_formed``
  is the share of episodes with one at or before ``H``; its median and 90th percentile over all
  episodes (``null``, printed ``>H``, where that quantile did not form by ``H``);
* ``risky_rate``: the env's ``risky_states`` (docs/design.md §11: two robot bodies less than 5 cm
  apart, centres closer than 12 cm) as a share of the ``H`` steps; ``keepout_rate`` the share of
  robot-steps inside an obstacle's keep-out zone (the env's ``obstacle_violations``).

Also per terrain: the straight-line lower bound, initial distance / top speed
(``MAX_WHEEL_SPEED * WHEEL_RADIUS`` = 0.129 m/s, 6.4 mm per 0.05 s step), in steps, for the mean
robot and for the farthest robot of an episode (a formation cannot form sooner); the share of
robots closer to their goal at ``H_max`` than at reset; tipping (a robot whose up-axis z falls below
``TIPPED_UP_Z`` = 0.9 at any step, ``env.upright``; each one is listed with its step and the nearest
obstacle and robot); and where the robots outside the env's tolerance at ``H_max`` are: against an
obstacle column, against another robot or elsewhere, and how many of them are stalled (< 1 cm gained
in the last 40 steps).

    python benchmarks/formation_scripted.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

from envs.formation import (
    AXLE_HALF,
    BODY_RADIUS,
    MAX_WHEEL_SPEED,
    OBS_GOAL,
    OBS_HEADING,
    OBS_OBSTACLE,
    OBS_ROBOT,
    TIPPED_UP_Z,
    WHEEL_RADIUS,
    make_params,
)

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "formation_scripted.json"

FULL = dict(
    num_envs=64, horizons=(200, 400, 600), tolerances=(0.05, 0.08, 0.10), noise=2.0, terrain_seed=0
)
QUICK = dict(num_envs=4, horizons=(100, 150), tolerances=(0.05, 0.10), noise=2.0, terrain_seed=0)
CONTROLLER = dict(stop_fraction=0.6, turn_gain=2.0, slow_radius=0.10)


def go_to_goal(obs, stop_radius: float, turn_gain: float = 2.0, slow_radius: float = 0.10):
    """Wheel speeds ``[n, 2]`` (left, right) in ``[-1, 1]`` from observations ``[n, 8]``."""
    heading, goal = obs[..., OBS_HEADING], obs[..., OBS_GOAL]
    cross = heading[..., 0] * goal[..., 1] - heading[..., 1] * goal[..., 0]
    err = jnp.arctan2(cross, jnp.sum(heading * goal, axis=-1))  # > 0: the goal is to the left
    dist = jnp.linalg.norm(goal, axis=-1)
    turn = jnp.clip(turn_gain * err, -1.0, 1.0)
    forward = jnp.maximum(jnp.cos(err), 0.0) * jnp.minimum(dist / slow_radius, 1.0)
    wheels = jnp.clip(
        jnp.stack([forward - turn, forward + turn], axis=-1), -1.0, 1.0
    )  # right faster: turn left
    return jnp.where((dist < stop_radius)[..., None], 0.0, wheels)


def episode_fn(env, num_envs: int, steps: int, stop_radius: float):
    """``run(key, params)``: ``num_envs`` episodes of ``steps`` steps under ``go_to_goal``."""
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    policy = jax.vmap(
        lambda o: go_to_goal(o, stop_radius, CONTROLLER["turn_gain"], CONTROLLER["slow_radius"])
    )

    def run(key, params):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, num_envs), params
        )
        d0 = jax.vmap(env.goal_distance)(state)

        def body(c, k):
            obs, state = c
            actions = policy(obs)
            obs2, state2, _, _, last, info = step(
                jax.random.split(k, num_envs), state, actions, params
            )
            m = info["metrics"]
            out = dict(
                distance=jax.vmap(env.goal_distance)(state2),
                heading=obs[..., :2],
                obs_next=obs2,
                action=actions,
                risky=m["risky_states"],
                keepout=m["obstacle_violations"],
                up=jax.vmap(env.upright)(state2),
                last=last,
                formation_reached=m["formation_reached"],
                final_distance=m["final_distance"],
            )
            return (obs2, state2), out

        _, trace = jax.lax.scan(body, (obs, state), jax.random.split(k_run, steps))
        return d0, trace

    return jax.jit(run)


def quantile_steps(first: np.ndarray, q: float):
    """The ``q`` quantile of first-formation steps (``inf`` = never), ``None`` when it is never."""
    v = float(np.quantile(first, q, method="inverted_cdf"))
    return None if math.isinf(v) else v


def summarise(env, d0, tr, horizons, tolerances, v_step: float) -> dict:
    d0 = np.asarray(d0, np.float64)  # [E, n]
    dist = np.asarray(tr["distance"], np.float64)  # [T, E, n], after steps 1..T
    risky, keepout = np.asarray(tr["risky"]), np.asarray(tr["keepout"])
    h_max, num_envs = dist.shape[0], dist.shape[1]
    # the env's own formation metric at its last step, with its own tolerance
    assert bool(np.asarray(tr["last"])[-1].all()) and not bool(np.asarray(tr["last"])[:-1].any())
    own = np.asarray(tr["formation_reached"])[-1]
    mine = (dist[-1] < env.goal_tolerance).all(axis=-1)
    assert np.array_equal(own.astype(bool), mine), (own, mine)
    np.testing.assert_allclose(np.asarray(tr["final_distance"])[-1], dist[-1].mean(-1), rtol=1e-5)

    # sign convention: right wheel faster (a_right - a_left > 0) turns the robot counter-clockwise
    obs_next = np.asarray(tr["obs_next"], np.float64)
    h, h2, a = (
        np.asarray(tr["heading"], np.float64),
        obs_next[..., OBS_HEADING],
        np.asarray(tr["action"], np.float64),
    )
    yaw = np.arctan2(
        h[..., 0] * h2[..., 1] - h[..., 1] * h2[..., 0], np.sum(h * h2, axis=-1)
    )  # per step
    diff = a[..., 1] - a[..., 0]
    clear = np.abs(diff) > 0.5
    early = clear & (np.arange(h_max) < 10)[:, None, None]  # from rest, before robots meet anything
    ideal = (
        MAX_WHEEL_SPEED * WHEEL_RADIUS * env.substeps * env.timestep / (2 * AXLE_HALF)
    )  # rad/step per unit diff
    sign_check = dict(
        agree_first_10_steps=float(np.mean(np.sign(yaw[early]) == np.sign(diff[early])))
        if early.any()
        else None,
        agree_all_steps=float(np.mean(np.sign(yaw[clear]) == np.sign(diff[clear])))
        if clear.any()
        else None,
        yaw_per_step_over_ideal=float(np.sum(yaw * diff) / max(np.sum(diff * diff), 1e-12) / ideal),
    )

    # where the robots outside the env's tolerance are at the end: against an obstacle column,
    # against another robot, or elsewhere; and whether they still move (> 1 cm toward the goal
    # in the last 40 steps)
    out_tol = dist[-1] >= env.goal_tolerance
    near_obstacle = np.linalg.norm(obs_next[-1][..., OBS_OBSTACLE], axis=-1) < (
        env.obstacle_radius + env.cell + BODY_RADIUS + 0.01
    )
    near_robot = np.linalg.norm(obs_next[-1][..., OBS_ROBOT], axis=-1) < 2 * BODY_RADIUS + 0.01
    back = max(h_max - 41, 0)
    stalled = dist[back] - dist[-1] < 0.01
    n_robots = out_tol.size
    unreached = dict(
        share_of_robots=float(out_tol.mean()),
        at_obstacle=float((out_tol & near_obstacle).sum() / n_robots),
        at_robot=float((out_tol & near_robot & ~near_obstacle).sum() / n_robots),
        elsewhere=float((out_tol & ~near_robot & ~near_obstacle).sum() / n_robots),
        stalled=float((out_tol & stalled).sum() / n_robots),
    )

    far = d0.max(axis=1) / v_step
    formed_own = (dist < env.goal_tolerance).all(axis=-1)
    first_own = np.where(formed_own.any(axis=0), formed_own.argmax(axis=0) + 1.0, np.inf)
    rows = []
    for tol in tolerances:
        within = dist < tol  # [T, E, n]
        formed = within.all(axis=-1)  # [T, E]
        first = np.where(formed.any(axis=0), formed.argmax(axis=0) + 1.0, np.inf)  # steps, 1-based
        for hz in horizons:
            f = np.where(first <= hz, first, np.inf)
            rows.append(
                dict(
                    horizon=hz,
                    tolerance=tol,
                    formation_rate=float(formed[hz - 1].mean()),
                    robots_within=float(within[hz - 1].mean()),
                    final_distance=float(dist[hz - 1].mean()),
                    initial_distance=float(d0.mean()),
                    ever_formed=float(np.isfinite(f).mean()),
                    t_form_median=quantile_steps(f, 0.5),
                    t_form_p90=quantile_steps(f, 0.9),
                    t_form_median_of_formed=float(np.median(f[np.isfinite(f)]))
                    if np.isfinite(f).any()
                    else None,
                    risky_rate=float(risky[:hz].mean()),
                    keepout_rate=float(keepout[:hz].mean() / env.n_agents),
                    straight_bound_farthest_within_h=float((far <= hz).mean()),
                )
            )
    up = np.asarray(tr["up"])
    # every robot that tipped (up-axis z < TIPPED_UP_Z, 0.9): when, and how close the nearest
    # obstacle and robot were
    tips = []
    for e, i in np.argwhere(up.min(axis=0) < TIPPED_UP_Z):
        t = int(np.argmax(up[:, e, i] < TIPPED_UP_Z))
        o = obs_next[t, e, i] if t == 0 else obs_next[t - 1, e, i]
        tips.append(
            dict(
                episode=int(e),
                robot=int(i),
                step=t + 1,
                final_up_z=round(float(up[-1, e, i]), 3),
                obstacle_centre_m=round(float(np.linalg.norm(o[OBS_OBSTACLE])), 3),
                nearest_robot_m=round(float(np.linalg.norm(o[OBS_ROBOT])), 3),
                goal_distance_m=round(float(dist[t, e, i]), 3),
            )
        )
    return dict(
        num_envs=num_envs,
        steps=h_max,
        sign_check_right_faster_turns_ccw=sign_check,
        unreached_at_end=unreached,
        straight_bound_steps=dict(
            mean_robot=float(d0.mean() / v_step),
            farthest_robot_mean=float(far.mean()),
            farthest_robot_median=float(np.median(far)),
            farthest_robot_p90=float(np.quantile(far, 0.9)),
        ),
        robots_closer_than_start=float((dist[-1] < d0).mean()),
        robots_closer_or_within=float(((dist[-1] < d0) | (dist[-1] < env.goal_tolerance)).mean()),
        min_up_z=float(up.min()),
        robots_tipped=float((up.min(axis=0) < TIPPED_UP_Z).mean()),
        tipped=tips,
        stopped_at_end=float((np.abs(a[-1]).max(axis=-1) == 0).mean()),
        results=rows,
        episodes=dict(
            initial_distance=d0.round(4).tolist(),
            final_distance=dist[-1].round(4).tolist(),
            first_formed_step=[None if math.isinf(x) else int(x) for x in first_own],
            straight_bound_farthest=far.round(1).tolist(),
        ),
    )


def fmt_steps(x, hz):
    return f">{hz}" if x is None else f"{x:.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 envs, 150 steps (about a minute)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    ap.add_argument(
        "--num-envs", type=int, default=None, help="episodes per terrain (default 64, quick 4)"
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.num_envs:
        cfg["num_envs"] = args.num_envs
    info = machine()
    print_machine(info)

    from envs.core import make

    h_max = max(cfg["horizons"])
    env = make("formation", max_steps=h_max)
    stop_radius = CONTROLLER["stop_fraction"] * env.goal_tolerance
    dt = env.substeps * env.timestep
    v_step = MAX_WHEEL_SPEED * WHEEL_RADIUS * dt  # metres per control step at full wheel speed
    terrains = {
        "flat": make_params(0.0),
        f"rough {cfg['noise']:g}cm map {cfg['terrain_seed']}": make_params(
            cfg["noise"], cfg["terrain_seed"]
        ),
    }
    print(
        f"mode: {'quick' if args.quick else 'full'}; {cfg['num_envs']} episodes of {h_max} steps "
        f"per terrain; stop radius {stop_radius:.3f} m; top speed {v_step * 1000:.2f} mm/step",
        flush=True,
    )

    run = episode_fn(env, cfg["num_envs"], h_max, stop_radius)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    compiled = run.lower(key, terrains["flat"]).compile()
    compile_s = time.perf_counter() - t0
    print(f"compiled in {compile_s:.1f}s", flush=True)

    out_terrains = {}
    for name, params in terrains.items():
        t0 = time.perf_counter()
        d0, tr = jax.block_until_ready(compiled(key, params))
        run_s = time.perf_counter() - t0
        s = summarise(env, d0, tr, cfg["horizons"], cfg["tolerances"], v_step)
        s.update(
            name=name,
            noise=float(params.noise),
            terrain_seed=int(params.terrain_seed),
            run_s=run_s,
            steps_per_s=cfg["num_envs"] * h_max / run_s,
        )
        out_terrains[name] = s
        sc = s["sign_check_right_faster_turns_ccw"]
        print(
            f"  {name}: {run_s:.1f}s ({s['steps_per_s']:.0f} env steps/s); right wheel faster "
            f"turns ccw: {sc['agree_first_10_steps']:.3f} of steps 1-10, "
            f"{sc['agree_all_steps']:.3f} of all, yaw {sc['yaw_per_step_over_ideal']:.2f} x ideal; "
            f"min up-z {s['min_up_z']:.3f}",
            flush=True,
        )

    rows = []
    for name, s in out_terrains.items():
        for r in s["results"]:
            hz = r["horizon"]
            rows.append(
                [
                    name,
                    hz,
                    f"{r['tolerance']:.2f}",
                    f"{r['formation_rate']:.3f}",
                    f"{r['robots_within']:.3f}",
                    f"{r['final_distance']:.3f}",
                    f"{r['initial_distance']:.3f}",
                    f"{r['ever_formed']:.3f}",
                    fmt_steps(r["t_form_median"], hz),
                    fmt_steps(r["t_form_p90"], hz),
                    f"{r['risky_rate']:.3f}",
                    f"{r['keepout_rate']:.3f}",
                ]
            )
    print(
        "\nScripted go-to-goal controller (no learning); distances in metres, times in control "
        "steps of 0.05 s"
    )
    print(
        table(
            [
                "terrain",
                "H",
                "tol",
                "formed",
                "robots in",
                "final d",
                "initial d",
                "ever formed",
                "t_form med",
                "t_form p90",
                "risky",
                "keep-out",
            ],
            rows,
        )
    )
    print(
        "\nStraight-line lower bound, initial distance / top speed, in steps; robots at step "
        f"{h_max}: closer to their goal than at reset, tipped (up-axis z < {TIPPED_UP_Z} at any "
        f"step), outside {env.goal_tolerance:g} m and against an obstacle column / another robot / "
        "elsewhere, of those stalled (< 1 cm gained in 40 steps)"
    )
    bound_rows = []
    for n, s in out_terrains.items():
        b, u = s["straight_bound_steps"], s["unreached_at_end"]
        bound_rows.append(
            [n]
            + [f"{b[k]:.0f}" for k in ("mean_robot", "farthest_robot_median", "farthest_robot_p90")]
            + [
                f"{x:.3f}"
                for x in (
                    s["robots_closer_than_start"],
                    s["robots_tipped"],
                    u["share_of_robots"],
                    u["at_obstacle"],
                    u["at_robot"],
                    u["elsewhere"],
                    u["stalled"],
                )
            ]
        )
    print(
        table(
            [
                "terrain",
                "bound: mean robot",
                "farthest med",
                "farthest p90",
                "closer",
                "tipped",
                "outside",
                "at obstacle",
                "at robot",
                "elsewhere",
                "stalled",
            ],
            bound_rows,
        )
    )

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "formation_scripted",
                "quick": args.quick,
                "machine": info,
                "config": {
                    **cfg,
                    "horizons": list(cfg["horizons"]),
                    "tolerances": list(cfg["tolerances"]),
                    "seed": args.seed,
                    "controller": {**CONTROLLER, "stop_radius": stop_radius},
                    "env_goal_tolerance": env.goal_tolerance,
                    "top_speed_m_per_step": v_step,
                    "risky_definition": "two bodies < 5 cm apart (centres < 12 cm)",
                },
                "compile_s": compile_s,
                "terrains": out_terrains,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
