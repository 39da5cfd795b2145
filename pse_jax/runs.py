"""A run folder: resolved config, per-seed metrics CSV, Orbax checkpoints, curves and summary.

Layout of ``<run>/``::

    config.yaml      the resolved Hydra config (what ``resume=<run>`` reloads)
    metrics.csv      one row per seed and update
    checkpoints/     Orbax CheckpointManager: the full learner state (seed axis kept) + config
    curves.png       mean over seeds with its 95 % band against env steps
    summary.json     final numbers over seeds, random-policy baseline, timings
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import errno
import json
import logging
import math
import os
import shutil
import sys
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pse_jax.errors import (
    CheckpointError,
    NoSpace,
    RunFolderBusy,
    UsageError,
    disk_full,
    no_space_message,
)
from pse_jax.memory import tree_bytes

METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
CONFIG_FILE = "config.yaml"
CURVES_FILE = "curves.png"
LOCK_FILE = ".lock"


class RunFolder:
    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    # ------------------------------------------------------------------ metrics
    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS_FILE

    def append_metrics(self, rows: list[dict]) -> None:
        if not rows:
            return
        new = not self.metrics_path.exists()
        fields = list(rows[0])
        if (
            not new
        ):  # a run resumed from an older version keeps its header; newer columns are left out
            with open(self.metrics_path, newline="") as f:
                fields = next(csv.reader(f), fields)
        needs = sum(len(",".join(str(r.get(k, "")) for k in fields)) + 2 for r in rows)
        with writing(self.metrics_path, needs, "the metrics rows"):
            with open(self.metrics_path, "a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
                if new:
                    writer.writeheader()
                writer.writerows(rows)

    def read_metrics(self) -> list[dict]:
        """The rows of ``metrics.csv``, numbers parsed; a torn last row (a crash mid-write: no
        line end, or fields missing) is left out."""
        return self._read_rows()[0]

    def _read_rows(self) -> tuple[list[dict], int]:
        """``(rows, torn)``: the complete rows and how many torn ones were left out."""
        if not self.metrics_path.exists():
            return [], 0
        with open(self.metrics_path, newline="") as f:
            lines = f.read().splitlines(keepends=True)
        torn = 0
        if len(lines) > 1 and not lines[-1].endswith(("\n", "\r")):
            lines, torn = lines[:-1], 1  # every complete row ends with its line end
        rows = []
        for row in csv.DictReader(lines):
            if None in row.values() or None in row:  # too few or too many fields
                torn += 1
                continue
            rows.append({k: _number(v) for k, v in row.items()})
        return rows, torn

    def truncate_metrics(self, last_update: int) -> int:
        """Drop rows past ``last_update`` (written after the checkpoint a resume starts from) and
        torn rows; returns how many rows were torn."""
        rows, torn = self._read_rows()
        rows = [r for r in rows if r["update"] <= last_update]
        if self.metrics_path.exists():
            self.metrics_path.unlink()
        self.append_metrics(rows)
        return torn

    def missing_updates(self, last_update: int) -> dict[int, list[int]]:
        """Per seed, the updates up to ``last_update`` that have no row (cut by hand or lost)."""
        seen = {}
        for r in self.read_metrics():
            seen.setdefault(int(r["seed"]), set()).add(int(r["update"]))
        want = set(range(1, last_update + 1))
        return {s: sorted(want - got) for s, got in sorted(seen.items()) if want - got}

    # ------------------------------------------------------------------ summary
    def write_summary(self, summary: dict) -> None:
        with writing(self.path / SUMMARY_FILE), open(self.path / SUMMARY_FILE, "w") as f:
            json.dump(summary, f, indent=2, default=float)

    def read_summary(self) -> dict:
        with open(self.path / SUMMARY_FILE) as f:
            return json.load(f)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_manager(self):
        import orbax.checkpoint as ocp

        options = ocp.CheckpointManagerOptions(
            max_to_keep=2, create=True, enable_async_checkpointing=False
        )
        return ocp.CheckpointManager((self.path / "checkpoints").absolute(), options=options)

    def save_checkpoint(self, manager, step: int, state: Any, config: dict) -> None:
        """Write update ``step``'s checkpoint. A disk (or a file-size limit) too small for it is
        ``NoSpace`` before anything is written when it can be seen ahead, else when Orbax's
        write fails; either way the earlier checkpoints stay."""
        import orbax.checkpoint as ocp

        folder = (self.path / "checkpoints").absolute()
        needs = tree_bytes(state)
        _check_room(folder, step, needs)
        with _quiet_disk_full_noise() as quiet:
            try:
                manager.save(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(config)
                    ),
                )
                manager.wait_until_finished()
            except Exception as e:
                full = disk_full(e)
                if full is None:
                    raise
                quiet.keep()  # Orbax's threads go on printing after the save is given up
                raise NoSpace(no_space_message(full, needs, "the checkpoint")) from e
        if step not in manager.all_steps():  # Orbax skips a step below one it holds already
            raise CheckpointError(
                f"the checkpoint of update {step} was not written to {self.path / 'checkpoints'} "
                f"(it holds update {manager.latest_step()}): remove the later step folders "
                "that are not this run's"
            )

    def checkpoint_config(self, manager) -> dict | None:
        """The config saved with the latest checkpoint whose config can be read (``None`` when
        there is none), read without the state: what the checkpoint was trained with."""
        import orbax.checkpoint as ocp

        for step in sorted(manager.all_steps(), reverse=True):
            try:
                restored = manager.restore(
                    step, args=ocp.args.Composite(config=ocp.args.JsonRestore())
                )
            except Exception:  # noqa: BLE001  a damaged step: restore_checkpoint says which
                continue
            return restored["config"]
        return None

    def restore_checkpoint(
        self,
        manager,
        abstract_state: Any,
        step: int | None = None,
        warn=warnings.warn,
        optional: tuple[str, ...] = (),
        drop_unreadable: bool = False,
    ):
        """``(step, state, saved json)`` of the latest (or given) checkpoint, ``(None, None, None)``
        when there is none. A latest checkpoint that cannot be read (a truncated data file, a
        broken manifest) is skipped for the one before it, said through ``warn(message)``;
        ``CheckpointError`` when none can be read.

        ``optional``: top-level fields of the state that may differ from the checkpoint's (leaves
        it lacks start as zeros, leaves it has beyond them are dropped, said through ``warn``), for
        a reader that never uses them: after training, the rollout's env state and episode
        statistics, which change whenever an env gains a metric. Any other difference is an
        error that names the first differing field.

        ``drop_unreadable`` (a resuming trainer): the unreadable checkpoints after the one read
        are removed, so that the saves from there on are written (Orbax skips a step below the
        latest it holds) and the run's last checkpoint is its last update."""
        import orbax.checkpoint as ocp

        steps = sorted(manager.all_steps(), reverse=True) if step is None else [step]
        if not steps:
            return None, None, None
        # with optional fields the checkpoint is read as saved and matched here, leaf by leaf
        target = (
            ocp.args.StandardRestore() if optional else ocp.args.StandardRestore(abstract_state)
        )
        args = ocp.args.Composite(state=target, config=ocp.args.JsonRestore())
        failures = []
        for s in steps:
            try:
                restored = manager.restore(s, args=args)
                state, refilled = restored["state"], ""
                if optional:
                    state, refilled = _match_structure(state, abstract_state, optional)
            except Exception as e:  # noqa: BLE001  tensorstore/orbax raise many kinds on a damaged step
                failures.append(f"update {s} ({type(e).__name__}: {_first_line(e)})")
                continue
            if refilled:
                warn(
                    f"checkpoint {s} in {self.path / 'checkpoints'} was written by an earlier "
                    f"version of the training state: {refilled}"
                )
            if failures:
                dropped = ""
                if drop_unreadable:
                    for bad in steps[: steps.index(s)]:
                        shutil.rmtree(self.path / "checkpoints" / str(bad), ignore_errors=True)
                    manager.reload()
                    dropped = " (removed, to be trained and saved again)"
                warn(
                    f"checkpoint {', '.join(failures)} in {self.path / 'checkpoints'} cannot be "
                    f"read{dropped}: resuming from update {s} instead"
                )
            return s, state, restored["config"]
        manager.close()
        raise CheckpointError(
            f"no checkpoint in {self.path / 'checkpoints'} can be read: {', '.join(failures)}"
        )

    # ------------------------------------------------------------------ lock
    def lock(self) -> FolderLock:
        """Hold ``<run>/.lock`` (``flock``, released when the process ends, even by kill -9);
        ``RunFolderBusy`` when another process holds it. ``close()`` releases it and removes the
        file, so no lock file is left after any exit but a kill."""
        import fcntl

        self.path.mkdir(parents=True, exist_ok=True)
        path = self.path / LOCK_FILE
        while True:
            handle = open(path, "a+")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                pid = handle.read().strip() or "?"
                handle.close()
                raise RunFolderBusy(
                    f"{self.path} is being trained by another process (pid {pid}): wait for it "
                    "or stop it before resuming"
                ) from None
            try:  # the file locked must still be the one at the path (a holder removes it)
                same = os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            handle.close()
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        return FolderLock(path, handle)


class FolderLock:
    """A held ``RunFolder.lock``: ``close()`` removes the lock file, then releases it."""

    def __init__(self, path: Path, handle):
        self.path, self.handle = path, handle

    def close(self) -> None:
        if self.handle.closed:
            return
        try:
            self.path.unlink()  # while still held: a waiting locker then sees another file
        except FileNotFoundError:
            pass
        self.handle.close()


@contextlib.contextmanager
def writing(path: str | os.PathLike, needs: int | None = None, what: str = "the write"):
    """A full disk met while writing ``path`` is ``NoSpace`` naming it (and ``needs`` bytes)."""
    try:
        yield
    except OSError as e:
        full = disk_full(e)
        if full is None:
            raise
        full.filename = full.filename or str(path)
        raise NoSpace(no_space_message(full, needs, what)) from e


def _check_room(folder: Path, step: int, needs: int) -> None:
    """``NoSpace`` when the free disk space under ``folder``, or the process's file-size limit
    (``ulimit -f``), is smaller than a checkpoint of ``needs`` bytes."""
    import resource

    where = folder / str(step)
    probe = folder if folder.exists() else folder.parent
    free = shutil.disk_usage(probe).free
    if free < needs:
        full = OSError(errno.ENOSPC, f"{free} bytes free", str(where))
        raise NoSpace(no_space_message(full, needs, "the checkpoint"))
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and limit < needs:
        full = OSError(errno.EFBIG, f"a file-size limit, ulimit -f, of {limit} bytes", str(where))
        raise NoSpace(no_space_message(full, needs, "the checkpoint"))


class _QuietNoise:
    """While a checkpoint is written: drop the logged copies of a disk-full error (Orbax's
    writer threads log each with a traceback, asyncio its futures never retrieved) and the
    "Event loop is closed" errors tensorstore's callbacks raise once Orbax has given the save
    up (printed as unraisable)."""

    def __init__(self):
        self.kept = False
        self.previous_hook = sys.unraisablehook

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        return disk_full(error) is None and disk_full(ValueError(record.getMessage())) is None

    def hook(self, unraisable) -> None:
        if unraisable.exc_type is RuntimeError and str(unraisable.exc_value) == (
            "Event loop is closed"
        ):
            return
        self.previous_hook(unraisable)

    def keep(self) -> None:
        """Leave the filters on: the failed save's threads print after it returns."""
        self.kept = True


@contextlib.contextmanager
def _quiet_disk_full_noise():
    quiet = _QuietNoise()
    loggers = [logging.getLogger(name) for name in ("absl", "asyncio")]
    for logger in loggers:
        logger.addFilter(quiet)
    sys.unraisablehook = quiet.hook
    try:
        yield quiet
    finally:
        if not quiet.kept:
            for logger in loggers:
                logger.removeFilter(quiet)
            sys.unraisablehook = quiet.previous_hook


def _first_line(e: BaseException, limit: int = 160) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _path_names(keypath) -> tuple[str, ...]:
    """A leaf's path as the field names, keys and indices Orbax stores it under."""
    return tuple(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in keypath)


def _match_structure(saved: Any, abstract: Any, optional: tuple[str, ...]) -> tuple[Any, str]:
    """``(state shaped as abstract, what was refilled)`` from a checkpoint restored as saved (nested
    dicts): its leaves where the paths and shapes agree, zeros for leaves under ``optional`` that it
    lacks; ``ValueError`` naming the first other difference."""
    import jax
    import jax.numpy as jnp

    have = {_path_names(p): v for p, v in jax.tree_util.tree_flatten_with_path(saved)[0]}
    wanted, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    leaves, zeros = [], []
    for keypath, leaf in wanted:
        name = _path_names(keypath)
        if name in have:
            if tuple(have[name].shape) != tuple(leaf.shape):
                raise ValueError(
                    f"{'/'.join(name)} has shape {tuple(have[name].shape)} in the checkpoint, "
                    f"{tuple(leaf.shape)} here"
                )
            leaves.append(jnp.asarray(have[name], leaf.dtype))
        elif name[0] in optional:
            leaves.append(jnp.zeros(leaf.shape, leaf.dtype))
            zeros.append("/".join(name))
        else:
            raise ValueError(f"the checkpoint has no {'/'.join(name)}")
    known = {_path_names(p) for p, _ in wanted}
    extra = [n for n in have if n not in known]
    outside = [n for n in extra if n[0] not in optional]
    if outside:
        raise ValueError(
            f"the checkpoint has {'/'.join(outside[0])}, which this code's state does not"
        )
    said = [f"{', '.join(zeros)} not in it (zeros here)"] if zeros else []
    said += [f"{', '.join('/'.join(n) for n in extra)} dropped"] if extra else []
    return jax.tree_util.tree_unflatten(treedef, leaves), "; ".join(said)


def _number(v: str):
    try:
        x = float(v)
    except ValueError:
        return v
    return int(x) if x.is_integer() and "." not in v and "e" not in v.lower() else x


# ----------------------------------------------------------------------------------------------
# Aggregation over seeds
# ----------------------------------------------------------------------------------------------


def per_seed(rows: Iterable[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(env_steps [U], values [S, U])`` of one metric from metrics rows."""
    rows = list(rows)
    seeds = sorted({int(r["seed"]) for r in rows})
    updates = sorted({int(r["update"]) for r in rows})
    index = {u: i for i, u in enumerate(updates)}
    values = np.full((len(seeds), len(updates)), np.nan)
    steps = np.zeros(len(updates))
    for r in rows:
        i = index[int(r["update"])]
        values[seeds.index(int(r["seed"])), i] = float(r[key])
        steps[i] = float(r["env_steps"])
    return steps, values


SOFTWARE = (
    "pse_jax",
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "chex",
    "flashbax",
    "numpy",
    "mujoco",
    "mujoco-mjx",
)


def software_versions() -> dict:
    """The installed versions of the packages a run's numbers rest on (those missing are left
    out), Python's and JAX's backend: in another install a run's last digits may differ, and
    contact physics (formation) lets them grow (docs/design.md §15)."""
    import platform
    from importlib import metadata

    import jax

    found = {"python": platform.python_version(), "backend": jax.default_backend()}
    for name in SOFTWARE:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    found.update(code_commit())
    return found


def code_commit() -> dict:
    """``{"commit": sha, "dirty": bool}`` of the git checkout this package runs from (``dirty``:
    tracked files changed since that commit), or ``{"commit": None}`` outside a checkout."""
    import subprocess

    here = Path(__file__).resolve().parent

    def git(*args):
        return subprocess.run(
            ["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10
        )

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": None}
        changed = git("status", "--porcelain", "--untracked-files=no")
        return {"commit": head.stdout.strip(), "dirty": bool(changed.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None}


def final_stats(rows: list[dict], key: str, tail: float = 0.1, bounds=None) -> dict:
    """Mean over the last ``tail`` share of updates (at least one) per seed, then mean, std and
    the 95 % t-interval (``ci95``) over seeds, inside the metric's ``bounds`` (kept as
    ``range``; ``pse_jax.intervals``)."""
    from pse_jax.intervals import mean_interval

    _, values = per_seed(rows, key)
    k = max(1, int(math.ceil(tail * values.shape[1])))
    with warnings.catch_warnings():  # no episode finished in a tiny run: nan, said as such
        warnings.simplefilter("ignore", RuntimeWarning)
        seed_means = np.nanmean(values[:, -k:], axis=1)
    _, low, high = mean_interval(seed_means, bounds=bounds)
    stats = {
        "mean": float(np.mean(seed_means)),
        "std": float(np.std(seed_means)),
        "ci95": [low, high],
        "per_seed": [float(x) for x in seed_means],
    }
    if bounds is not None:
        stats["range"] = list(bounds)
    return stats


# ----------------------------------------------------------------------------------------------
# Plots
# ----------------------------------------------------------------------------------------------


def plot_curves(
    runs: list[tuple[str, list[dict]]], keys: list[str], path: str | os.PathLike, baselines=None
):
    """One panel per metric: mean over seeds with its 95 % t band, one line per run; a run
    without a metric is left out of that panel. Each run keeps its colour in every panel, and
    every panel's legend names the runs it draws.

    ``baselines``: optional ``{metric: value}`` drawn as a dashed line (the random policy).
    """
    import matplotlib
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    from pse_jax.intervals import curve

    palette = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    colour = {label: palette[i % len(palette)] for i, (label, _) in enumerate(runs)}
    fig = Figure(figsize=(4.2 * len(keys), 3.4))
    axes = fig.subplots(1, len(keys), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for label, rows in runs:
            if not rows or key not in rows[0]:
                continue
            steps, values = per_seed(rows, key)
            steps, mean, low, high = curve(steps, values)
            ax.plot(steps, mean, color=colour[label], label=f"{label} (n={values.shape[0]})")
            ax.fill_between(steps, low, high, color=colour[label], alpha=0.2)
        if baselines and key in baselines:
            ax.axhline(baselines[key], color="grey", linestyle="--", label="random policy")
        ax.set_xlabel("env steps per seed")
        ax.set_title(key.replace("_", " "))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    with writing(path):
        fig.savefig(path, dpi=120)


# ----------------------------------------------------------------------------------------------
# New and saved run folders
# ----------------------------------------------------------------------------------------------


def default_run_dir(conf: dict) -> Path:
    """``runs/<env>-<alg>-<mode>-<time stamp>``: a new run's folder when ``out=`` is not given."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return (
        Path("runs") / f"{conf['env']['name']}-{conf['alg']['name']}-{conf['pse']['mode']}-{stamp}"
    )


def read_saved_config(path: Path) -> dict:
    """A run folder's ``config.yaml`` as a dict; ``UsageError`` when it is not
    one this CLI wrote."""
    import yaml

    try:
        saved = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        why = type(e).__name__
        raise UsageError(
            f"cannot read {path.parent}: its config.yaml is not valid YAML ({why})"
        ) from None
    needed = {
        "env": "name",
        "alg": "name",
        "pse": "mode",
    }  # what resume_config chooses the groups by
    missing = [
        f"{k}.{v}"
        for k, v in needed.items()
        if not isinstance(saved, dict) or not isinstance(saved.get(k), dict) or v not in saved[k]
    ]
    if missing:
        raise UsageError(
            f"cannot read {path.parent}: its config.yaml has no {missing[0]} (is it a run folder?)"
        )
    return saved


def check_new_folder(path: Path, what: str) -> None:
    """Refuse (``UsageError``) a new run's or sweep's folder that is a file, holds anything, or
    cannot be created; creates it (empty) otherwise."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"out={path} is a file, not a folder: pick another out=")
    if path.is_dir() and any(path.iterdir()):
        if (path / "config.yaml").exists() or (path / "sweep.yaml").exists():
            raise UsageError(f"{path} already holds a {what}: pick another out= or resume={path}")
        raise UsageError(f"{path} exists and is not empty (not a {what} folder): pick another out=")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the {what} folder {path}: {e.strerror}") from None
    import tempfile

    try:  # a read-only folder (or file system) is refused now, not at the first file written
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise UsageError(f"cannot write in the {what} folder {path}: {e.strerror}") from None


def find_evaluation(run_dir: Path, name: str) -> Path | None:
    """The evaluation ``name`` (``greedy-episodes32-seed0``) of a run: ``eval/<name>.json`` as
    named before files carried the update, else the ``eval/<name>-update<U>.json`` of the latest
    update, or that exact file when ``name`` ends in ``-update<U>``; ``None`` when there is none."""
    import glob
    import re

    folder = Path(run_dir) / "eval"
    exact = folder / f"{name}.json"
    if exact.exists():
        return exact
    updates = []
    for p in folder.glob(f"{glob.escape(name)}-update*.json"):
        m = re.fullmatch(re.escape(name) + r"-update(\d+)\.json", p.name)
        if m:
            updates.append((int(m.group(1)), p))
    return max(updates)[1] if updates else None
