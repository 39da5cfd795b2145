"""A run folder loaded back for what comes after training (``evaluate``, ``render``): its saved
config, its learner and every seed's state from the latest good checkpoint; and the env a
trained policy is run in, the run's own or the same env under other env parameters."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from pse_jax.experiment import Experiment, UsageError


@dataclasses.dataclass
class TrainedRun:
    path: Path
    exp: Experiment  # the run's own config, rebuilt
    learner: Any  # train.learner.Learner
    states: Any  # every seed's learner state, seeds the leading axis
    update: int  # the checkpoint's update count

    @property
    def seeds(self) -> int:
        return self.exp.run.seeds

    def seed_state(self, index: int):
        """One seed's learner state (``UsageError`` for an index the run does not have)."""
        import jax

        if not (isinstance(index, int) and 0 <= index < self.seeds):
            raise UsageError(
                f"seed index must be in [0, {self.seeds}) for {self.path}, got {index}"
            )
        return jax.tree_util.tree_map(lambda x: x[index], self.states)


def checkpoint_source(run_dir: Path) -> tuple[Path, int, int]:
    """``(folder holding checkpoints/, this run's position, runs' count)`` for a run folder: a
    ``train`` run keeps its own checkpoints (position 0 of 1); a sweep cell
    (``<sweep>/cells/<name>/``) is one of the cells of a compiled group whose state
    ``<sweep>/groups/g<k>/`` checkpoints, cell ``i``'s seeds at ``i * seeds ...`` of the run axis,
    in the group's order in ``sweep.yaml``. ``UsageError`` when neither holds."""
    import yaml

    from pse_jax.sweep import SWEEP_FILE, group_folder

    if (run_dir / "checkpoints").is_dir():
        return run_dir, 0, 1
    sweep = run_dir.parent.parent / SWEEP_FILE
    if run_dir.parent.name == "cells" and sweep.exists():
        cells = yaml.safe_load(sweep.read_text())["cells"]
        mine = [c for c in cells if c["name"] == run_dir.name]
        if mine:
            group = [c["name"] for c in cells if c["group"] == mine[0]["group"]]
            store = group_folder(sweep.parent, mine[0]["group"])
            if (store / "checkpoints").is_dir():
                return store, group.index(run_dir.name), len(group)
            raise UsageError(
                f"{run_dir}'s group {store} has no checkpoint yet (no checkpoints/ folder)"
            )
    raise UsageError(f"{run_dir} has no checkpoint yet (no checkpoints/ folder)")


def load_trained(run_dir: Path) -> TrainedRun:
    """The run in ``run_dir`` (a ``train`` run folder or a sweep's cell folder) at its latest good
    checkpoint; ``UsageError`` when it is not a run folder or has no checkpoint yet."""
    import jax
    import jax.numpy as jnp

    from pse_jax.experiment import build, resume_config
    from pse_jax.runs import CONFIG_FILE, RunFolder, read_saved_config

    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).exists():
        raise UsageError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    exp = build(resume_config(read_saved_config(run_dir / CONFIG_FILE), []))
    learner = exp.learner()
    store, position, count = checkpoint_source(run_dir)
    folder = RunFolder(store)
    seeds = exp.run.seeds
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(exp.run.seed), seeds), (count, 1))
    abstract = jax.eval_shape(jax.vmap(learner.init), keys)
    manager = folder.checkpoint_manager()
    try:
        # what comes after training runs fresh episodes: the rollout's env state is never read
        update, states, _ = folder.restore_checkpoint(
            manager,
            abstract,
            optional=("envs",),
            warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True),
        )
    finally:
        manager.close()
    if states is None:
        raise UsageError(f"{run_dir} has no checkpoint yet")
    states = jax.tree_util.tree_map(lambda x: x[position * seeds : (position + 1) * seeds], states)
    return TrainedRun(path=run_dir, exp=exp, learner=learner, states=states, update=int(update))


def env_under(run: TrainedRun, overrides: list[str]):
    """``(env, env_params, overrides applied)``: the run's env, with ``env.*`` ``overrides``
    (``env.noise=5``) applied to its saved config; ``UsageError`` for any other key, or for one
    that changes what the trained networks read or write (observation, state, agents, actions)."""
    from pse_jax.experiment import build, compose, saved_overrides

    bad = [
        o
        for o in overrides
        if not o.startswith("env.") or "=" not in o or o.startswith("env.name=")
    ]
    if bad:
        raise UsageError(
            "only env parameters can be changed for a trained policy (env.<field>=<value>), got "
            f"{bad[0]!r}"
        )
    if not overrides:
        return run.exp.env, run.exp.env_params, []
    changed = {o.partition("=")[0] for o in overrides}
    exp = build(compose(saved_overrides(run.exp.conf, leave_out=changed) + list(overrides)))
    env, trained = exp.env, run.exp.env
    for what in ("n_agents", "obs_dim", "state_dim"):
        if getattr(env, what) != getattr(trained, what):
            raise UsageError(
                f"{' '.join(overrides)} changes the env's {what} ({getattr(trained, what)} -> "
                f"{getattr(env, what)}): the trained networks cannot read it"
            )
    if env.action_space != trained.action_space:
        raise UsageError(
            f"{' '.join(overrides)} changes the env's actions: the trained networks cannot act in "
            "it"
        )
    return env, exp.env_params, list(overrides)
