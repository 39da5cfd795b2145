"""TensorBoard event files beside a run's ``metrics.csv`` (``logger=tensorboard``): one event
folder per seed, ``<run>/tensorboard/seed<k>/``, the CSV's columns as scalars under the CSV's
names, at the env steps of the row (``tensorboard --logdir <run>/tensorboard``); a nan (no
episode ended in that update) is left out. Written with
``tensorboardX`` (the ``tensorboard`` extra). A resumed run appends new event files; rows the
CSV dropped on resume (past the checkpoint) stay in the older event files, as TensorBoard shows
any rewritten step."""

from __future__ import annotations

import math
from pathlib import Path

from pse_jax.errors import MissingExtra

SKIP = ("seed", "update", "env_steps")  # the row's coordinates, not scalars


def check_available() -> None:
    """``MissingExtra`` when ``tensorboardX`` is not installed."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError as err:
        raise MissingExtra(
            'logger=tensorboard needs tensorboardX: pip install -e ".[tensorboard]"'
        ) from err


class EventLog:
    """Scalars of CSV rows (``{"seed", "update", "env_steps", name: value, ...}``) as event
    files: a ``pse_jax.metrics_log.MetricsLog``."""

    def __init__(self, run_dir: Path):
        self.root, self.writers = Path(run_dir) / "tensorboard", {}

    def write(self, rows: list[dict]) -> None:
        from tensorboardX import SummaryWriter

        for row in rows:
            seed = int(row["seed"])
            if seed not in self.writers:
                self.writers[seed] = SummaryWriter(str(self.root / f"seed{seed}"))
            for name, value in row.items():
                if name not in SKIP and math.isfinite(
                    value
                ):  # nan: no episode ended in that update
                    self.writers[seed].add_scalar(name, value, int(row["env_steps"]))
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
