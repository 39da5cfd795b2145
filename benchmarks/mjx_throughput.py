"""MJX against plain C MuJoCo: control steps per second of the formation env's robot model.

What is timed, on one and the same ``MjModel`` (the formation env's: 4 e-puck robots on a
64 x 64 heightfield, here one fixed terrain of peak height 2 cm with its walls and obstacle
columns; timestep 0.01, implicitfast, Newton, 4 iterations, 8 line-search iterations):

* ``mjx``: one ``jax.jit`` call that runs ``lax.scan`` over ``T`` control steps of
  ``vmap(control_step)`` over ``N`` copies, a control step being 5 ``mjx.step`` calls with
  uniformly random wheel speeds drawn inside the scan;
* ``env``: the same with the whole ``FormationChange.step`` (per-env heightfield from the state,
  observations, rewards, metrics), still ``vmap`` over ``N`` envs in a ``scan``;
* ``c``: ``mujoco.mj_step`` 5 times per control step in a Python loop on one ``MjData``, with
  random wheel speeds from numpy.

A control step is 5 physics steps of all 4 robots. Compilation is timed on its own and not
counted; each MJX call is run ``repeats`` times (median reported), interleaved with a C run of
``c_steps`` control steps before every MJX call, so both see the same machine load. The ratio is
MJX control steps/s (all ``N`` copies together) over C control steps/s (one model).

    python benchmarks/mjx_throughput.py [--quick | --device] [--out PATH]

``--device`` runs batches of up to 8192 envs on JAX's default device (a GPU where one is
present) and writes ``benchmarks/results/mjx_throughput_device.json`` unless ``--out`` says
otherwise; memory per env is XLA's buffer sizes of the compiled call (``memory_analysis``).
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

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "mjx_throughput.json"
DEVICE_OUT = HERE / "results" / "mjx_throughput_device.json"

FULL = dict(
    sizes=(1, 16, 64, 256),
    work=2048,
    min_t=8,
    max_t=200,
    repeats=3,
    c_steps=200,
    kinds=("mjx", "env"),
)
# for an accelerator: thousands of envs per call (on this CPU a call at 8192
# envs would take ~10 min)
DEVICE = dict(
    sizes=(1, 256, 1024, 4096, 8192),
    work=65536,
    min_t=8,
    max_t=200,
    repeats=3,
    c_steps=200,
    kinds=("mjx", "env"),
)
QUICK = dict(sizes=(1, 16), work=64, min_t=4, max_t=16, repeats=2, c_steps=20, kinds=("mjx", "env"))


def rate(x: float) -> str:
    return f"{x / 1e3:.2f}k" if x >= 1e3 else f"{x:.0f}"


def steps_for(n: int, cfg: dict) -> int:
    return int(min(cfg["max_t"], max(cfg["min_t"], cfg["work"] // n)))


def build():
    """The env, its fixed-terrain ``MjModel`` and ``mjx.Model``, and one reset state."""
    import mujoco  # noqa: F401
    from mujoco import mjx

    from envs.core import make
    from envs.formation import make_params

    env = make("formation")
    params = make_params(2.0, terrain_seed=0)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    mj_model = env.mj_model
    env.load_episode(mj_model, state.terrain, state.obstacles)
    model = mjx.put_model(mj_model)
    return env, params, state, mj_model, model


class MJXRunner:
    """A compiled ``scan`` of ``T`` batched control steps and its inputs, ready to time."""

    def __init__(self, kind: str, env, params, state, model, num_envs: int, steps: int):
        from mujoco import mjx

        substeps, nu = env.substeps, env.mj_model.nu
        states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), state)

        if kind == "mjx":
            data = mjx.make_data(model).replace(qpos=state.qpos)
            # the model is an argument of the compiled call (not a constant folded into it)
            carry0 = (
                model,
                jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), data),
            )

            def control(m, d, ctrl):
                d = d.replace(ctrl=ctrl)
                d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, substeps)
                return d

            def one_step(carry, key):
                ctrl = jax.random.uniform(key, (num_envs, nu), minval=-1.0, maxval=1.0) * 6.28
                return (
                    carry[0],
                    jax.vmap(control, in_axes=(None, 0, 0))(carry[0], carry[1], ctrl),
                ), jnp.zeros(())
        else:
            carry0 = states

            def one_step(carry, key):
                k_a, k_s = jax.random.split(key)
                actions = jax.random.uniform(
                    k_a, (num_envs, env.n_agents, 2), minval=-1.0, maxval=1.0
                )
                _, carry, reward, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                    jax.random.split(k_s, num_envs), carry, actions, params
                )
                return carry, reward.sum()

        def rollout(key, carry):
            carry, rewards = jax.lax.scan(one_step, carry, jax.random.split(key, steps))
            return carry, rewards.sum()

        self.key, self.carry = jax.random.PRNGKey(1), carry0
        t = time.perf_counter()
        self.compiled = jax.jit(rollout).lower(self.key, self.carry).compile()
        self.compile_s = time.perf_counter() - t
        self.control_steps = num_envs * steps
        jax.block_until_ready(self.compiled(self.key, self.carry))  # warm-up, not counted
        self.times: list[float] = []

    def time_once(self) -> float:
        t = time.perf_counter()
        out = jax.block_until_ready(self.compiled(self.key, self.carry))
        self.times.append(time.perf_counter() - t)
        qpos = out[0][1].qpos if isinstance(out[0], tuple) else out[0].qpos
        assert bool(jnp.isfinite(qpos).all())
        return self.times[-1]

    def memory(self, num_envs: int) -> dict:
        """XLA's buffer sizes of the compiled call (arguments, outputs,
        temporaries), and per env."""
        stats = self.compiled.memory_analysis()
        if stats is None:
            return {}
        total = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
        return {
            "argument_bytes": stats.argument_size_in_bytes,
            "output_bytes": stats.output_size_in_bytes,
            "temp_bytes": stats.temp_size_in_bytes,
            "bytes_per_env": total / num_envs,
        }

    def result(self) -> dict:
        med = statistics.median(self.times)
        return {
            "steps_per_s": self.control_steps / med,
            "median_call_s": med,
            "compile_s": self.compile_s,
            "control_steps_per_call": self.control_steps,
            "call_s": self.times,
        }


class CRunner:
    """Plain C MuJoCo: ``mj_step`` in a Python loop on one ``MjData``."""

    def __init__(self, mj_model, qpos, substeps: int, seed: int = 0):
        import mujoco

        self.mujoco, self.model, self.substeps = mujoco, mj_model, substeps
        self.data = mujoco.MjData(mj_model)
        self.qpos0 = np.asarray(qpos, np.float64)
        self.rng = np.random.default_rng(seed)
        self.rates: list[float] = []

    def time_once(self, steps: int) -> float:
        m, d, step = self.model, self.data, self.mujoco.mj_step
        self.mujoco.mj_resetData(m, d)
        d.qpos[:] = self.qpos0
        ctrls = self.rng.uniform(-6.28, 6.28, (steps, m.nu))
        t = time.perf_counter()
        for k in range(steps):
            d.ctrl[:] = ctrls[k]
            for _ in range(self.substeps):
                step(m, d)
        dt = time.perf_counter() - t
        assert np.isfinite(d.qpos).all()
        self.rates.append(steps / dt)
        return dt

    def result(self) -> dict:
        return {"steps_per_s": statistics.median(self.rates), "rates": self.rates}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="batch 1 and 16, few steps (about a minute)"
    )
    ap.add_argument(
        "--device",
        action="store_true",
        help=(
            "batches up to 8192 envs, for an accelerator (jax's default device; C MuJoCo on its "
            "host)"
        ),
    )
    ap.add_argument(
        "--out",
        default=None,
        help=f"JSON output (default {DEFAULT_OUT}, with --device {DEVICE_OUT})",
    )
    args = ap.parse_args(argv)
    if args.quick and args.device:
        ap.error("--quick and --device exclude each other")
    cfg = QUICK if args.quick else DEVICE if args.device else FULL
    mode = "quick" if args.quick else "device" if args.device else "full"
    info = machine()
    print_machine(info)
    import mujoco

    print(
        f"mode: {mode}; mujoco {mujoco.__version__}; batch sizes {list(cfg['sizes'])}; "
        f"median of {cfg['repeats']} calls; one control step = 5 physics steps of 4 robots",
        flush=True,
    )
    env, params, state, mj_model, model = build()
    c = CRunner(mj_model, state.qpos, env.substeps)
    c.time_once(cfg["c_steps"])  # warm-up
    c.rates.clear()

    results = []
    for kind in cfg["kinds"]:
        for n in cfg["sizes"]:
            steps = steps_for(n, cfg)
            runner = MJXRunner(kind, env, params, state, model, n, steps)
            c_rates = []
            for _ in range(cfg["repeats"]):  # interleaved: a C run before every MJX call
                c.time_once(cfg["c_steps"])
                c_rates.append(c.rates[-1])
                runner.time_once()
            r = {
                "impl": kind,
                "num_envs": n,
                "steps": steps,
                **runner.result(),
                "memory": runner.memory(n),
                "c_steps_per_s_interleaved": statistics.median(c_rates),
            }
            r["ratio_mjx_over_c"] = r["steps_per_s"] / r["c_steps_per_s_interleaved"]
            results.append(r)
            print(
                f"  {kind} N={n}: {rate(r['steps_per_s'])} control steps/s, C "
                f"{rate(r['c_steps_per_s_interleaved'])} (ratio {r['ratio_mjx_over_c']:.2f}, "
                f"compile {r['compile_s']:.1f}s)",
                flush=True,
            )

    print(
        "\nMJX vs C MuJoCo (control steps/s; MJX counts all N copies; C steps one model, "
        "interleaved)"
    )
    print(
        table(
            [
                "impl",
                "N",
                "T",
                "MJX steps/s",
                "C steps/s",
                "MJX/C",
                "call s",
                "compile s",
                "KiB per env",
            ],
            [
                [
                    r["impl"],
                    r["num_envs"],
                    r["steps"],
                    rate(r["steps_per_s"]),
                    rate(r["c_steps_per_s_interleaved"]),
                    f"{r['ratio_mjx_over_c']:.2f}",
                    f"{r['median_call_s']:.2f}",
                    f"{r['compile_s']:.1f}",
                    f"{r['memory'].get('bytes_per_env', float('nan')) / 1024:.0f}",
                ]
                for r in results
            ],
        )
    )

    out = Path(args.out or (DEVICE_OUT if args.device else DEFAULT_OUT))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "mjx_throughput",
                "quick": args.quick,
                "mode": mode,
                "machine": info,
                "mujoco": mujoco.__version__,
                "config": {**cfg, "sizes": list(cfg["sizes"]), "kinds": list(cfg["kinds"])},
                "results": results,
                "c_mujoco": c.result(),
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
