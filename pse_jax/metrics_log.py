"""Where a run's per-update metrics go: the CSV rows of a chunk (``chunk_rows``) and the loggers
that write them (``metrics.csv`` always, TensorBoard event files with ``logger=tensorboard``, wandb
runs with ``logger=wandb``), behind one protocol."""

from __future__ import annotations

from typing import Protocol

from pse_jax.chunks import PARAMS_FINITE


class MetricsLog(Protocol):
    """Where a run folder's CSV rows (``chunk_rows``) go, a chunk at a time."""

    def write(self, rows: list[dict]) -> None: ...

    def close(self) -> None: ...


class CsvLog:
    """Rows appended to a run folder's ``metrics.csv`` (``RunFolder.append_metrics``)."""

    def __init__(self, folder):
        self.folder = folder

    def write(self, rows: list[dict]) -> None:
        self.folder.append_metrics(rows)

    def close(self) -> None:
        pass  # every write opens and closes the file


LOGGERS = ("csv", "tensorboard", "wandb")


def check_logger(logger: str) -> None:
    """``MissingExtra`` naming the extra a logger needs when it is not installed."""
    if logger == "tensorboard":
        from pse_jax.tensorboard import check_available
    elif logger == "wandb":
        from pse_jax.wandb_log import check_available
    else:
        return
    check_available()


def open_loggers(logger: str, folder) -> list[MetricsLog]:
    """The loggers of one run folder under ``run.logger``: its CSV always, with ``tensorboard``
    also event files (``pse_jax.tensorboard.EventLog``), with ``wandb`` also a wandb run per seed
    (``pse_jax.wandb_log.WandbLog``)."""
    logs: list[MetricsLog] = [CsvLog(folder)]
    if logger == "tensorboard":
        from pse_jax.tensorboard import EventLog

        logs.append(EventLog(folder.path))
    elif logger == "wandb":
        from pse_jax.wandb_log import WandbLog

        logs.append(WandbLog(folder.path))
    return logs


def chunk_rows(
    metrics: dict, seeds: int, chunk: int, trained_s: float = 0.0, chunk_s: float = 0.0
) -> list[dict]:
    """CSV rows ``(seed, update, env_steps, wall_time_s, ...)`` from chunk metrics ``{name: [seeds,
    chunk]}``. ``wall_time_s``: training seconds (no compile) of the whole compiled group by the
    end of the update, ``trained_s`` before the chunk plus an equal part of its ``chunk_s`` per
    update; every run of the group shares it."""
    import numpy as np

    names = sorted(k for k in metrics if k not in ("env_steps", "update", PARAMS_FINITE))
    rows = []
    for u in range(chunk):
        wall = round(trained_s + chunk_s * (u + 1) / chunk, 4)
        for s in range(seeds):
            row = {
                "seed": s,
                "update": int(metrics["update"][s, u]),
                "env_steps": int(metrics["env_steps"][s, u]),
                "wall_time_s": wall,
            }
            row.update({k: float(np.asarray(metrics[k])[s, u]) for k in names})
            rows.append(row)
    return rows
