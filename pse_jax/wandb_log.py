"""Weights & Biases runs beside a run's ``metrics.csv`` (``logger=wandb``, the ``wandb`` extra).

One wandb run per seed, as JaxMARL's and CleanRL's users find them: grouped by the run folder
(``group=<folder name>``), named ``<folder>-seed<k>``, with the resolved config (``config.yaml``)
and the run folder's absolute path as its config, and every CSV column under the CSV's name
against ``env_steps`` (``define_metric``: a resumed run's rows after its checkpoint may repeat
env steps the wandb run saw already, which a step axis would refuse). Each wandb run's id is
derived from the run folder and the seed, so a resumed run appends to the same wandb runs. The
files go to ``<run>/wandb/``. wandb's own settings apply: ``WANDB_MODE=offline`` (the tests),
``WANDB_PROJECT`` (default ``pse_jax``), ``WANDB_ENTITY``. A nan (no episode ended in that
update) is left out.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

from pse_jax.errors import MissingExtra

SKIP = ("seed", "update")  # the row's coordinates (env_steps is logged: the x axis)


def check_available() -> None:
    """``MissingExtra`` when ``wandb`` is not installed."""
    try:
        import wandb  # noqa: F401
    except ImportError as err:
        raise MissingExtra('logger=wandb needs wandb: pip install -e ".[wandb]"') from err


def run_id(run_dir: Path, seed: int) -> str:
    """A wandb run id for seed ``seed`` of the run folder ``run_dir``, the same on every resume."""
    digest = hashlib.sha1(str(Path(run_dir).resolve()).encode()).hexdigest()[:12]
    return f"{digest}-seed{seed}"


class WandbLog:
    """CSV rows (``{"seed", "update", "env_steps", name: value, ...}``) logged to one wandb run
    per seed: a ``pse_jax.metrics_log.MetricsLog``."""

    def __init__(self, run_dir: Path):
        import yaml

        self.run_dir = Path(run_dir)
        config_file = self.run_dir / "config.yaml"
        self.config = yaml.safe_load(config_file.read_text()) if config_file.exists() else {}
        self.runs = {}

    def _run(self, seed: int):
        import wandb

        if seed not in self.runs:
            run = wandb.init(
                project=os.environ.get("WANDB_PROJECT", "pse_jax"),
                group=self.run_dir.name,
                name=f"{self.run_dir.name}-seed{seed}",
                id=run_id(self.run_dir, seed),
                resume="allow",
                job_type="train",
                dir=str(self.run_dir),
                config={**self.config, "run_dir": str(self.run_dir.resolve()), "seed_index": seed},
                reinit="create_new",  # one process holds a wandb run per seed
            )
            run.define_metric("env_steps")
            run.define_metric("*", step_metric="env_steps")
            self.runs[seed] = run
        return self.runs[seed]

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            values = {k: v for k, v in row.items() if k not in SKIP and math.isfinite(float(v))}
            self._run(int(row["seed"])).log(values)

    def close(self) -> None:
        for run in self.runs.values():
            run.finish()
        self.runs = {}
