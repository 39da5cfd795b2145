"""``python -m pse_jax.export RUN --out DIR [--seed-index 0]``: one seed's greedy policy, taken out
of this codebase.

Writes to ``DIR``:

* ``policy.jax``: the greedy policy (``Learner.greedy``) as a serialized ``jax.export`` artifact,
  its weights baked in, for any number of envs at once: ``carry, actions = policy.call(carry,
  obs)`` with ``obs [B, N, d]`` float32 and ``carry`` the recurrent state (``[B, N, h]`` for a
  GRU policy, ``[B, ...]`` zeros otherwise) — callable with ``jax`` alone, without ``pse_jax``;
* ``policy.json``: what the artifact reads and returns (shapes with ``B`` for the batch, dtypes,
  the initial carry, the env and run it came from) and the few lines that call it;
* ``weights.npz`` and ``forward.py`` (``pse_jax.numpy_policy``): the same greedy policy as plain
  weights and a numpy forward pass, for a robot without JAX — for the MLP and GRU networks
  (MAPPO's actor, QMIX's agent network, MADDPG's actor); message-passing networks get the
  ``jax.export`` artifact only.

Refused with one line: a folder without a checkpoint, an unknown seed index, an existing
non-empty ``DIR``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.experiment import UsageError
from pse_jax.options_help import STYLES

ARTIFACT, SIGNATURE, WEIGHTS, FORWARD = "policy.jax", "policy.json", "weights.npz", "forward.py"
ACTING_NETWORK = {"mappo": "actor", "qmix": "agent", "maddpg": "actor"}  # in Learner.params(state)
USE = """import json, numpy as np
from jax import export
policy = export.deserialize(bytearray(open("policy.jax", "rb").read()))
spec = json.load(open("policy.json"))
B = 1  # envs at once
carry = np.zeros([B] + spec["carry"]["shape"][1:], spec["carry"]["dtype"])
obs = np.zeros([B] + spec["obs"]["shape"][1:], "float32")  # your observations [B, N, d]
carry, actions = policy.call(carry, obs)"""


def exported_policy(learner, env, state):
    """``(jax.export.Exported, initial carry for one env)``: ``learner.greedy(state)`` vmapped
    over a symbolic batch ``B`` of envs."""
    import jax
    import jax.numpy as jnp
    from jax import export

    carry0, act = learner.greedy(state)
    batched = jax.jit(jax.vmap(act))
    (b,) = export.symbolic_shape("B")
    spec = lambda x: jax.ShapeDtypeStruct((b,) + tuple(jnp.shape(x)), jnp.result_type(x))  # noqa: E731
    carry_spec = jax.tree_util.tree_map(spec, carry0)
    obs_spec = jax.ShapeDtypeStruct((b, env.n_agents, env.obs_dim), jnp.float32)
    return export.export(batched)(carry_spec, obs_spec), carry0


def numpy_spec(run, state):
    """``(flat weights, spec)`` of the greedy policy for ``numpy_policy.Policy``, or ``(None,
    reason)`` when its network has no numpy forward pass."""
    import numpy as np
    from flax.traverse_util import flatten_dict

    from envs.core import Discrete

    conf, env = run.exp.conf, run.exp.env
    alg = conf["alg"]["name"]
    if conf["alg"].get("network", "mlp") not in (None, "mlp"):
        return (
            None,
            f"alg.network={conf['alg']['network']} has no numpy forward pass (use policy.jax)",
        )
    params = run.learner.params(state)[ACTING_NETWORK[alg]]["params"]
    weights = {"/".join(k): np.asarray(v) for k, v in flatten_dict(params).items()}
    spec = {
        "activation": conf["alg"].get("activation", "relu"),
        "n_agents": env.n_agents,
        "obs_dim": env.obs_dim,
    }
    if isinstance(env.action_space, Discrete):
        spec["output"] = "argmax"
    elif alg == "qmix":
        from envs.discretised import Discretised

        spec["output"], spec["action_grid"] = (
            "grid",
            np.asarray(Discretised(env, run.exp.alg.action_step).grid).tolist(),
        )
    elif alg == "maddpg":
        spec["output"] = "tanh"
    else:
        spec.update(
            output="clip", low=float(env.action_space.low), high=float(env.action_space.high)
        )
    return weights, spec


def export_run(run_dir: Path, out: Path, seed_index: int = 0) -> Path:
    """Export seed ``seed_index`` of the run in ``run_dir`` into the new folder ``out``."""
    from pse_jax.trained import load_trained

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UsageError(f"--out {out} exists and is not an empty folder: choose a new one")
    return write_export(load_trained(run_dir), seed_index, out)


def write_export(run, seed_index: int, out: Path) -> Path:
    """The export files (module docstring) of one seed of a ``trained.TrainedRun``; everything is
    built before the first file is written."""
    import inspect

    import jax
    import numpy as np

    from pse_jax import numpy_policy

    state = run.seed_state(seed_index)
    exported, carry0 = exported_policy(run.learner, run.exp.env, state)
    leaves = jax.tree_util.tree_leaves(carry0)
    if len(leaves) != 1:
        raise UsageError(
            f"the {run.exp.conf['alg']['name']} policy's recurrent state is not one array: "
            "it cannot be exported with this signature"
        )
    carry, blob = np.asarray(leaves[0]), exported.serialize()
    weights, spec = numpy_spec(run, state)
    env, action = run.exp.env, exported.out_avals[1]
    signature = {
        "run": str(run.path),
        "update": run.update,
        "seed_index": seed_index,
        "env": run.exp.conf["env"],
        "alg": run.exp.conf["alg"]["name"],
        "pse": run.exp.conf["pse"]["mode"],
        "obs": {"shape": ["B", env.n_agents, env.obs_dim], "dtype": "float32"},
        "carry": {"shape": ["B", *carry.shape], "dtype": str(carry.dtype)},
        "actions": {
            "shape": ["B", *[int(d) for d in action.shape[1:]]],
            "dtype": str(action.dtype),
        },
        "platforms": list(exported.platforms),
        "use": USE,
        "numpy": None if weights is None else {**spec, "carry_shape": list(carry.shape)},
        "numpy_missing": None if weights is not None else spec,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / ARTIFACT).write_bytes(blob)
    if weights is not None:
        np.savez(out / WEIGHTS, **weights)
        shutil.copy(inspect.getsourcefile(numpy_policy), out / FORWARD)
    (out / SIGNATURE).write_text(json.dumps(signature, indent=1))
    extra = (
        f", {out / WEIGHTS}, {out / FORWARD}"
        if weights is not None
        else f" (no numpy version: {spec})"
    )
    print(
        f"seed {seed_index} of {run.path} at update {run.update} -> {out / ARTIFACT} "
        f"({len(blob):,} bytes), {out / SIGNATURE}{extra}"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pse_jax.export", description=__doc__.split("\n")[0], epilog=STYLES
    )
    ap.add_argument("run", type=Path, help="a run folder of python -m pse_jax.train")
    ap.add_argument(
        "--out",
        type=Path,
        required=True,
        help=(
            "a new (or empty) folder for policy.jax, policy.json and (MLP and GRU networks) "
            "weights.npz and forward.py"
        ),
    )
    ap.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds to export")
    args = ap.parse_args(argv)
    return run_command(lambda: export_run(args.run, args.out, args.seed_index))


if __name__ == "__main__":
    sys.exit(main())
