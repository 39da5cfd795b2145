"""Where a training update spends its time: XLA's profiler on the trainer's compiled call.

What is profiled: the call ``python -m pse_jax.train`` runs for a config — a ``lax.scan`` over
``CHUNK`` updates of each of the config's seeds, vmapped or one at a time as the trainer
decides (``pse_jax.chunks.chunk_program`` and ``vmap_block``) — compiled, run once to warm up,
then once under ``jax.profiler.trace``. The trace's events on XLA's CPU threads
are the compiled program's operations (fusions, matmuls, loops); each is attributed to a part of
the update by the ``jax.named_scope`` its HLO instruction carries (``train/mappo.py``: rollout,
gae, adaptive, shuffle, loss, optimizer) and, inside the loss, to the actor or critic and to the
forward or backward pass. A fused operation carries the scope of one of the operations it fused,
so the split is approximate at the edges.

The time per part is *busy* time summed over XLA's threads (two on this machine), so the parts
add up to more than the wall time of an update when both cores work. The wall time per update is
the profiled call's, divided by ``CHUNK``.

    python benchmarks/profile_update.py [--quick] [--config "OVERRIDES" ...] [--out PATH]

``--config`` profiles the given train overrides instead of the stored set (repeatable).
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

from pse_jax.chunks import chunk_program, vmap_block
from pse_jax.experiment import build, compose

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "profile_update.json"
# one chunk per pse.remeasure_every (10): the profiled call (updates 10-19, after the warm-up's
# 0-9) holds one adaptive measurement, as every 10 updates of training do
CHUNK = 10

JAXMARL_GRU = (
    "env=jaxmarl pse=none seeds=1 alg.num_envs=16 alg.rollout_len=128 alg.num_minibatches=4 "
    "alg.lr=2e-3 alg.anneal_lr=true alg.recurrent=true alg.gru_features=128 alg.chunk_len=128 "
    "alg.hidden=[128] alg.activation=tanh alg.max_grad_norm=0.5 alg.vf_coef=0.5"
)
CONFIGS = {
    "default job (env=wildlife, pse=pse, 4 seeds)": "env=wildlife",
    "env=wildlife env.group=d4, pse=pse (4 seeds)": "env=wildlife env.group=d4",
    "env=wildlife pse=none (4 seeds)": "env=wildlife pse=none",
    "MAPPO-GRU at JaxMARL's settings (1 seed)": JAXMARL_GRU,
}
QUICK = {
    "env=wildlife pse=none alg.num_envs=4 (1 seed)": (
        "env=wildlife pse=none seeds=1 alg.num_envs=4 alg.rollout_len=20"
    )
}

SCOPES = (
    "rollout",
    "gae",
    "adaptive",
    "shuffle",
    "replay",
    "sample",
    "optimizer",
)  # MAPPO's; the off-policy update's
NETWORKS = {
    "Actor": "actor",
    "Critic": "critic",
    "RecurrentQ": "agent Q",
    "MonotonicMixer": "mixer",
    "ActionCritic": "Q critic",
}  # the loss's flax modules, by the names their scopes carry


def part(op_name: str) -> str:
    """The part of an update an operation belongs to, from its ``op_name`` metadata."""
    scopes = op_name.split("/")
    for scope in SCOPES:
        if any(s == scope or s.endswith(f"({scope})") for s in scopes):
            return scope
    if any(s == "loss" or s.endswith("(loss)") for s in scopes):
        net = next(
            (v for k, v in NETWORKS.items() if re.search(rf"\b{k}\b", op_name)),
            "augment, ratio, consistency",
        )
        return f"loss: {net} {'backward' if 'transpose(' in op_name else 'forward'}"
    return "other (loop control, metrics, carry copies)"


def instruction_scopes(hlo_text: str) -> dict:
    """HLO instruction name -> its ``op_name`` metadata. An instruction without one (XLA drops it
    from some matmuls and copies it makes) gets that of its fused computation's first instruction
    with one, else of its first operand with one."""
    names, calls, operands = {}, {}, {}
    computation_scope, current = {}, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" "):
            head = re.match(r"(?:ENTRY )?%?([\w.\-]+) ", line)
            current = head.group(1) if head else None
            continue
        inst = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = \S+ [\w\-]+\(([^)]*)\)", line)
        if not inst:
            continue
        operands[inst.group(1)] = re.findall(r"%([\w.\-]+)", inst.group(2))
        call = re.search(r"calls=%([\w.\-]+)", line)
        if call:
            calls[inst.group(1)] = call.group(1)
        op = re.search(r'op_name="([^"]*)"', line)
        if op:
            names.setdefault(inst.group(1), op.group(1))
            if current is not None:
                computation_scope.setdefault(current, op.group(1))

    def scope(name, depth=0):
        if name in names:
            return names[name]
        if name in calls and calls[name] in computation_scope:
            return computation_scope[calls[name]]
        if depth < 4:
            for operand in operands.get(name, ()):
                found = scope(operand, depth + 1)
                if found:
                    return found
        return ""

    return {name: scope(name) for name in operands}


def profile(overrides: str) -> dict:
    exp = build(compose(overrides.split()))
    learner = exp.learner()
    seeds = exp.run.seeds
    init = jax.jit(jax.vmap(learner.init))
    state = init(jax.random.split(jax.random.PRNGKey(0), seeds))

    block = vmap_block(None, learner, seeds, sharded=False)
    compiled = jax.jit(chunk_program(learner, CHUNK, seeds, block)).lower(state).compile()
    scopes = instruction_scopes(compiled.as_text())
    state = jax.block_until_ready(compiled(state)[0])  # warm-up
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir):
            t = time.perf_counter()
            jax.block_until_ready(compiled(state))
            wall = time.perf_counter() - t
        data = jax.profiler.ProfileData.from_file(
            glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)[0]
        )
    busy, ops = collections.Counter(), collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if "Eigen" not in line.name:  # XLA's CPU worker threads
                continue
            for event in line.events:
                if event.name.startswith(
                    ("ThunkExecutor", "while", "conditional", "cond.", "call", "end: ")
                ):
                    # containers (their bodies are counted) and the ends of asynchronous ones
                    continue
                op_name = scopes.get(event.name, "")
                busy[part(op_name)] += event.duration_ns
                ops[(event.name, op_name)] += event.duration_ns
    per_update = lambda ns: ns / 1e6 / CHUNK  # noqa: E731
    total = sum(busy.values())
    return {
        "overrides": overrides,
        "seeds": seeds,
        "vmap_block": block,
        "env_steps_per_update": exp.alg.steps_per_update * seeds,
        "wall_ms_per_update": wall * 1e3 / CHUNK,
        "busy_ms_per_update": per_update(total),
        "parts": {k: {"busy_ms": per_update(v), "share": v / total} for k, v in busy.most_common()},
        "top_ops": [
            {"op": k[0], "op_name": k[1], "busy_ms": per_update(v)} for k, v in ops.most_common(15)
        ],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small config (< 1 min)")
    ap.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="OVERRIDES",
        help='train overrides to profile instead of the stored set, e.g. "env=wildlife pse=none"',
    )
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    # The parts are read from the named scopes in each HLO instruction's op_name, which JAX writes
    # only with tracebacks in the lowered locations (its defaults; the test suite turns them off
    # to lower faster, and without them only the outermost scopes survive). A persistent
    # compilation cache would hand back a program compiled without them: its key ignores locations.
    jax.config.update("jax_traceback_in_locations_limit", 10)
    jax.config.update("jax_include_full_tracebacks_in_locations", True)
    jax.config.update("jax_enable_compilation_cache", False)
    info = machine()
    print_machine(info)
    configs = {c: c for c in args.config} if args.config else QUICK if args.quick else dict(CONFIGS)
    try:
        import jaxmarl  # noqa: F401
    except ImportError:
        configs = {k: v for k, v in configs.items() if "env=jaxmarl" not in v}
    results = {}
    for label, overrides in configs.items():
        r = results[label] = profile(overrides)
        print(
            f"\n{label}: {r['wall_ms_per_update']:.1f} ms per update (wall), "
            f"{r['busy_ms_per_update']:.1f} ms busy over XLA's threads",
            flush=True,
        )
        print(
            table(
                ["part", "busy ms / update", "share"],
                [
                    [k, f"{v['busy_ms']:.1f}", f"{100 * v['share']:.0f} %"]
                    for k, v in r["parts"].items()
                ],
            )
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "profile_update",
                "quick": args.quick,
                "machine": info,
                "chunk": CHUNK,
                "results": results,
            },
            indent=1,
        )
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
