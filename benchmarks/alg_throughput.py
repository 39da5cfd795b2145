"""Training throughput of every algorithm: MAPPO (feed-forward and GRU), QMIX and MADDPG with
``pse=none``, ``pse=pse`` (one drawn image) and every image.

``pse`` is the default PSE (``pse=pse``: adaptive weights, ``pse.images=1``, one drawn image per
real sample); ``pse-all`` the same with ``pse.images=all`` (every element's image, the
supplement's way). ``--modes`` adds two yardsticks that are not training modes: ``da`` (naive
augmentation with one drawn image: the extra pass and its augmentation, no consistency term and
no measurement) and ``copy`` (the same loss with each drawn image replaced by a copy of the real
sample, ``pse.augment_each`` swapped out while the program is traced: one extra pass of both
networks and nothing else, the floor of any method that runs them on one more sample).
The wildlife and navigation rows run under the group each env is built with
(``wildlife-d4``: ``env.group=d4``; wildlife's default is C4, navigation's D4), so that the
sampled images' cost is seen not to grow with ``|G|`` while every-image's does.

What is timed: compiled ``learner.update`` s of each algorithm's *default* config (the one
``python -m pse_jax.train alg=<alg>`` runs; ``mappo-gru`` is MAPPO with ``alg.recurrent=true``),
as the trainer runs them: a ``lax.scan`` over ``CHUNK`` updates, vmapped over ``--seeds`` seeds
(default 1; the default job trains 4), per call (``pse_jax/chunks.py``). ``CHUNK`` is
``pse.remeasure_every``, so every timed call holds one of the adaptive PSE's measurements, as
training does on average. For MAPPO an update is a rollout of 16 x 100 env steps and 4 x 2 minibatch
steps; for QMIX and MADDPG a rollout of 8 x 25 env steps, the replay insert and ``grad_steps``
gradient steps on replay samples (with a full-enough buffer: the state timed has been trained past
``learning_starts``). Env steps/s = ``steps_per_update`` / median time per update; "grad steps/s"
counts the gradient steps. The algorithms do different amounts of learning per env step, so env
steps/s compares what a user waits for at the default budgets, not implementation quality.

How: every config is compiled once, advanced a few updates (so that the off-policy learners do
their gradient steps), then all of one env's configs are timed interleaved, one update each per
round, for ``repeats`` rounds on the same input state (``block_until_ready``), so that they see
the same machine load; the median is reported. The envs run one after another, each env's
programs freed before the next env's compile.

``--networks`` times MAPPO's networks instead, side by side on the input they are built for
(wildlife's egocentric observation, ``env.obs=egocentric``): the MLP, the MPN and the EQ-MPN
(``alg.network=mlp|mpn|eqmpn``), each with ``pse=none`` and ``pse=pse``; it writes
``results/network_throughput.json``.

    python benchmarks/alg_throughput.py [--quick] [--networks] [--algs mappo,qmix]
        [--envs wildlife,wildlife-d4] [--modes none,copy,da,pse] [--seeds 4] [--out PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import statistics
import sys
import time
from pathlib import Path

import jax
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

from envs.core import make
from pse_jax.pse import PSEConfig
from train import algorithm

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "alg_throughput.json"
NETWORKS_OUT = HERE / "results" / "network_throughput.json"

CHUNK = 10  # updates per compiled call: one adaptive measurement each (pse.remeasure_every)
MODES = {
    "none": dict(mode="none", weight=0.0, value_weight=0.0),
    "pse": {},
    "pse-all": dict(images="all"),
    "da": dict(mode="da"),
    "copy": dict(mode="da"),  # traced with copies for images (``copies_for_images``)
}


@contextlib.contextmanager
def copies_for_images(on: bool):
    """While a learner is traced: ``pse.augment_each`` gives every image the real sample's own
    data (the ``copy`` yardstick)."""
    if not on:
        yield
        return
    import jax.numpy as jnp

    from pse_jax import pse as P

    real = P.augment_each

    def copies(group, batch, roles, element):
        images = element.shape[0]
        return type(batch)(
            **{
                name: x if roles.get(name) == P.KEEP else jnp.broadcast_to(x, (images,) + x.shape)
                for name, x in batch._asdict().items()
            }
        )

    P.augment_each = copies
    try:
        yield
    finally:
        P.augment_each = real


VARIANTS = {
    "mappo": ("mappo", {}),
    "mappo-gru": ("mappo", {"recurrent": True}),
    "qmix": ("qmix", {}),
    "maddpg": ("maddpg", {}),
    "mappo-mpn": ("mappo", {"network": "mpn"}),
    "mappo-eqmpn": ("mappo", {"network": "eqmpn"}),
}
ENVS = {
    "wildlife-egocentric": ("wildlife", {"obs": "egocentric"}),
    "wildlife-d4": ("wildlife", {"group": "d4"}),
    "cooperative_navigation-c4": ("cooperative_navigation", {"group": "c4"}),
}  # a name: (registered env, its options)
FULL = dict(
    envs=("wildlife", "wildlife-d4", "cooperative_navigation-c4", "cooperative_navigation"),
    algs=("mappo", "mappo-gru", "qmix", "maddpg"),
    modes=("none", "pse", "pse-all"),
    repeats=7,
    overrides={},
)
QUICK = dict(
    envs=("cooperative_navigation",),
    algs=("mappo", "mappo-gru", "qmix", "maddpg"),
    modes=("none",),
    repeats=2,
    overrides={
        "mappo": dict(num_envs=4, rollout_len=20, update_epochs=1),
        "qmix": dict(num_envs=2, seq_len=10, burn_in=2, batch_size=4, grad_steps=1),
        "maddpg": dict(num_envs=2, batch_size=32, grad_steps=1),
    },
)
NETWORK_GRID = dict(
    envs=("wildlife-egocentric",),
    algs=("mappo", "mappo-mpn", "mappo-eqmpn"),
    modes=("none", "pse"),
    repeats=7,
    overrides={},
)
NETWORK_QUICK = dict(
    envs=("wildlife-egocentric",),
    algs=("mappo-mpn", "mappo-eqmpn"),
    modes=("none",),
    repeats=2,
    overrides={"mappo": dict(num_envs=2, rollout_len=20, update_epochs=1)},
)


class Bench:
    def __init__(self, env_name: str, alg: str, mode: str, overrides: dict, seeds: int = 1):
        registered, options = ENVS.get(env_name, (env_name, {}))
        env = make(registered, **options)
        name, variant = VARIANTS[alg]
        config_cls, module = algorithm(name)
        self.cfg = config_cls(pse=PSEConfig(**MODES[mode]), **variant, **overrides)
        self.env, self.alg, self.mode = env_name, alg, mode
        learner = module.make_learner(self.cfg, env)
        self.seeds = seeds
        state = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.PRNGKey(0), seeds))

        def chunk(state, start):  # the update count unbatched, as in pse_jax/chunks.py
            def body(carry, _):
                s, step = carry
                s, metrics = learner.update(s, step)
                return (s, step + 1), metrics

            return jax.lax.scan(body, (state, start), None, CHUNK)[0][0]

        t = time.perf_counter()
        run = jax.jit(lambda states: jax.vmap(chunk, in_axes=(0, None))(states, states.update[0]))
        with copies_for_images(mode == "copy"):
            self.compiled = run.lower(state).compile()
        self.compile_s = time.perf_counter() - t
        warm = -(-getattr(self.cfg, "learning_starts", 0) // (self.cfg.rollout_len * CHUNK)) + 1
        for _ in range(
            warm
        ):  # past learning_starts: the off-policy updates do their gradient steps
            state = self.compiled(state)
        c = self.cfg
        self.grad_steps = (
            c.grad_steps if hasattr(c, "grad_steps") else c.update_epochs * c.num_minibatches
        )
        self.state = jax.block_until_ready(state)
        self.times: list[float] = []

    def time_once(self) -> None:
        t = time.perf_counter()
        jax.block_until_ready(self.compiled(self.state))
        self.times.append(time.perf_counter() - t)

    def result(self) -> dict:
        s = statistics.median(self.times) / CHUNK
        steps = self.cfg.steps_per_update * self.seeds  # every seed's env steps of one update
        return {
            "env": self.env,
            "alg": self.alg,
            "mode": self.mode,
            "seeds": self.seeds,
            "steps_per_update": steps,
            "grad_steps_per_update": self.grad_steps,
            "update_s": s,
            "steps_per_s": steps / s,
            "grad_steps_per_s": self.grad_steps * self.seeds / s,
            "compile_s": self.compile_s,
            "update_call_s": self.times,
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="one env, pse=none, tiny configs (< 1 min)"
    )
    ap.add_argument(
        "--networks",
        action="store_true",
        help="MAPPO's MLP, MPN and EQ-MPN on wildlife's egocentric input",
    )
    ap.add_argument(
        "--algs",
        default=None,
        help="comma-separated subset of the algorithms (default: all of the grid's)",
    )
    ap.add_argument(
        "--envs",
        default=None,
        help="comma-separated subset of the envs (default: all of the grid's)",
    )
    ap.add_argument(
        "--modes",
        default=None,
        help="comma-separated modes (default: the grid's none,pse,pse-all; also da, copy)",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="seeds vmapped in each call (the default job trains 4; 1 times one learner alone)",
    )
    ap.add_argument(
        "--out",
        default=None,
        help=f"JSON output (default {DEFAULT_OUT}, {NETWORKS_OUT} with --networks)",
    )
    args = ap.parse_args(argv)
    cfg = (
        (NETWORK_QUICK if args.quick else NETWORK_GRID)
        if args.networks
        else (QUICK if args.quick else FULL)
    )
    if args.seeds < 1:
        ap.error(f"--seeds must be a positive integer, got {args.seeds}")
    if args.algs:
        cfg = {**cfg, "algs": tuple(a for a in cfg["algs"] if a in args.algs.split(","))}
    if args.modes:
        unknown = set(args.modes.split(",")) - set(MODES)
        if unknown:
            ap.error(
                f"unknown --modes {', '.join(sorted(unknown))}: choose from {', '.join(MODES)}"
            )
        cfg = {**cfg, "modes": tuple(args.modes.split(","))}
    if args.envs:
        cfg = {**cfg, "envs": tuple(e for e in cfg["envs"] if e in args.envs.split(","))}
    name = "network_throughput" if args.networks else "alg_throughput"
    args.out = args.out or str(NETWORKS_OUT if args.networks else DEFAULT_OUT)
    info = machine()
    print_machine(info)
    rows = []
    for e in cfg["envs"]:  # one env's configs at a time, timed side by side, then freed
        benches = []
        for a in cfg["algs"]:
            for m in cfg["modes"]:
                b = Bench(e, a, m, cfg["overrides"].get(VARIANTS[a][0], {}), args.seeds)
                print(f"  compiled {e} {a} pse={m}: {b.compile_s:.1f}s", flush=True)
                benches.append(b)
        for _ in range(cfg["repeats"]):
            for b in benches:
                b.time_once()
        rows += [b.result() for b in benches]
        del benches, b
        gc.collect()
        jax.clear_caches()  # dozens of compiled programs at once exhaust LLVM's code memory
    none = {(r["env"], r["alg"]): r for r in rows if r["mode"] == "none"}
    for r in rows:
        base = none.get((r["env"], r["alg"]))
        r["pse_over_none_time"] = r["update_s"] / base["update_s"] if base else None
    print(
        f"\n{'tiny (--quick)' if args.quick else 'default'} configs, {args.seeds} seed(s) per "
        f"call, median of {cfg['repeats']} interleaved calls of {CHUNK} updates"
    )
    print(
        table(
            [
                "env",
                "alg",
                "pse",
                "env steps/update",
                "update ms",
                "env steps/s",
                "grad steps/s",
                "time vs none",
            ],
            [
                [
                    r["env"],
                    r["alg"],
                    r["mode"],
                    r["steps_per_update"],
                    f"{r['update_s'] * 1e3:.1f}",
                    f"{r['steps_per_s']:,.0f}",
                    f"{r['grad_steps_per_s']:,.1f}",
                    "-" if r["mode"] == "none" else f"{r['pse_over_none_time']:.2f}x",
                ]
                for r in rows
            ],
        )
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": name,
                "quick": args.quick,
                "machine": info,
                "config": {**cfg, "seeds": args.seeds},
                "results": rows,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
