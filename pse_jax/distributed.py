"""Several processes, one job: JAX's multi-controller runtime under ``train`` and ``sweep``.

Every process of a job runs the same command line. ``launch(argv)`` takes the launch options
(``dist.coordinator=HOST:PORT dist.num_processes=N dist.process_id=I dist.timeout=S``) out of it,
before the config is composed, so they never reach a run's config, a sweep's cells or the
statistics' variants. Multi-process mode is on when those options say so, or when the launcher
does: ``srun`` (``SLURM_STEP_NUM_TASKS`` > 1) or ``mpirun`` (``OMPI_COMM_WORLD_SIZE`` > 1), whose
peers ``jax.distributed.initialize`` finds by itself. Anything else runs as one process.

In multi-process mode ``jax.devices()`` are the devices of every process: the run axis
(``cells x seeds``) is split over all of them (``pse_jax.sharding``) and each process feeds only
its own block. Process 0 (``is_primary``) holds the folder locks and writes every file but the
checkpoints, which Orbax writes from every process; the chunk metrics are gathered to it
(``gather``). Decisions that must be the same everywhere (save now, stop now, which folder) are
made on process 0 and shared (``on_primary``, ``agree``).

A peer that dies makes the next collective fail on every survivor: ``collective`` turns that into
``PeerLost``, which the command lines print as one line (``pse_jax.cli``). See docs/cluster.md.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
from collections.abc import Callable, Mapping
from typing import Any

from pse_jax.errors import ConfigError, RunFolderBusy, UsageError

PREFIX = "dist."
OPTIONS = ("coordinator", "num_processes", "process_id", "timeout")
DEFAULT_TIMEOUT_S = 300
HEARTBEAT_TIMEOUT_S = 100  # JAX's default: a peer silent this long stops the job
TEXT_BYTES = 1024  # the longest line process 0 shares (an error message, a folder)


class PeerLost(RuntimeError):
    """Another process of the job stopped (it died, or was killed): the collective failed."""


@dataclasses.dataclass(frozen=True)
class Launch:
    """How this process joins its job: ``num_processes == 1`` is a one-process run.
    ``coordinator is None`` with several processes: the launcher's variables say where (SLURM,
    Open MPI), found by ``jax.distributed.initialize``."""

    num_processes: int = 1
    process_id: int = 0
    coordinator: str | None = None
    timeout: int = DEFAULT_TIMEOUT_S
    source: str = "one process"  # what turned multi-process mode on, for messages


def split_launch(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """``(argv without the dist.* options, {option: value})``; an unknown ``dist.`` option or one
    given twice is a ``UsageError``."""
    rest, options = [], {}
    for arg in argv:
        key, eq, value = arg.partition("=")
        if not key.startswith(PREFIX):
            rest.append(arg)
            continue
        name = key[len(PREFIX) :]
        if name not in OPTIONS or not eq:
            raise UsageError(
                f"{arg} is not a launch option: they are "
                + ", ".join(f"{PREFIX}{o}=..." for o in OPTIONS)
            )
        if name in options:
            raise UsageError(f"{key} is given twice")
        options[name] = value
    return rest, options


def _integer(name: str, value: str, low: int) -> int:
    try:
        number = int(value)
    except ValueError:
        raise UsageError(f"{PREFIX}{name}={value} is not a whole number") from None
    if number < low:
        raise UsageError(f"{PREFIX}{name}={value} must be at least {low}")
    return number


def resolve(options: Mapping[str, str], environ: Mapping[str, str] = os.environ) -> Launch:
    """The ``Launch`` the options and the launcher's variables describe; ``UsageError`` for an
    inconsistent one (a process id past the count, a count without a coordinator)."""
    timeout = _integer("timeout", options.get("timeout", str(DEFAULT_TIMEOUT_S)), 1)
    explicit = {k: v for k, v in options.items() if k != "timeout"}
    if explicit:
        missing = [o for o in ("coordinator", "num_processes", "process_id") if o not in explicit]
        if missing:
            raise UsageError(
                f"{', '.join(PREFIX + m for m in missing)} missing: a multi-process launch by hand "
                f"names all of {PREFIX}coordinator=HOST:PORT, {PREFIX}num_processes=N and "
                f"{PREFIX}process_id=I"
            )
        count = _integer("num_processes", explicit["num_processes"], 1)
        pid = _integer("process_id", explicit["process_id"], 0)
        if pid >= count:
            raise UsageError(
                f"{PREFIX}process_id={pid} is not below {PREFIX}num_processes={count}: the "
                f"processes are numbered 0 to {count - 1}"
            )
        host, colon, port = explicit["coordinator"].rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UsageError(
                f"{PREFIX}coordinator={explicit['coordinator']} is not HOST:PORT (for example "
                f"{PREFIX}coordinator=node001:12345)"
            )
        return Launch(count, pid, explicit["coordinator"], timeout, "dist.* options")
    for count_var, id_var, name in (
        ("SLURM_STEP_NUM_TASKS", "SLURM_PROCID", "SLURM"),
        ("OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK", "Open MPI"),
    ):
        count = environ.get(count_var, "")
        if count.isdigit() and int(count) > 1:
            pid = environ.get(id_var, "")
            return Launch(int(count), int(pid) if pid.isdigit() else 0, None, timeout, name)
    return Launch(timeout=timeout)


def wait_for_coordinator(address: str, timeout: float, sleep: float = 0.25) -> None:
    """Return once ``address`` accepts a TCP connection; ``UsageError`` after ``timeout`` seconds.
    (JAX aborts the whole process, with a C++ stack trace, when it cannot reach the coordinator;
    this says it in one line first.)"""
    host, _, port = address.rpartition(":")
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=min(2.0, timeout)):
                return
        except OSError as e:
            why = e.strerror or type(e).__name__
            if time.monotonic() >= deadline:
                raise UsageError(
                    f"cannot reach the coordinator {address} within {PREFIX}timeout={timeout:g} s "
                    f"({why}): is process 0 of the job running, and is the address one this host "
                    "can reach?"
                ) from None
        time.sleep(sleep)


def launch(argv: list[str], environ: Mapping[str, str] = os.environ) -> list[str]:
    """Join the job ``argv``'s launch options (or the launcher) describe, before JAX starts its
    backend; ``-> argv without them``. One process: nothing is initialised."""
    rest, options = split_launch(argv)
    plan = resolve(options, environ)
    if plan.num_processes == 1 or is_multiprocess():
        return rest
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU peers talk over TCP
    # this code stops on SIGTERM itself (pse_jax.interrupt); JAX's preemption sync only logs noise
    jax.config.update("jax_enable_preemption_service", False)
    start = time.monotonic()
    if plan.coordinator is not None and plan.process_id != 0:
        wait_for_coordinator(plan.coordinator, plan.timeout)
    left = max(1, int(plan.timeout - (time.monotonic() - start)))
    kwargs = dict(initialization_timeout=left, heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S)
    if plan.coordinator is not None:
        kwargs.update(
            coordinator_address=plan.coordinator,
            num_processes=plan.num_processes,
            process_id=plan.process_id,
        )
    jax.distributed.initialize(**kwargs)
    return rest


def is_multiprocess() -> bool:
    """Whether this process is one of several in a job (``jax.distributed`` initialised)."""
    import jax

    return jax.distributed.is_initialized() and jax.process_count() > 1


def is_primary() -> bool:
    """Process 0 of a job (and every one-process run): the one that writes the files."""
    if not is_multiprocess():
        return True
    import jax

    return jax.process_index() == 0


def where() -> str:
    """``process I of N`` for messages (empty for one process)."""
    if not is_multiprocess():
        return ""
    import jax

    return f"process {jax.process_index()} of {jax.process_count()}"


LOST_PEER_SIGNS = ("Gloo", "gloo", "Connection reset", "UNAVAILABLE", "DEADLINE_EXCEEDED")


def lost_peer(e: BaseException) -> PeerLost | None:
    """The ``PeerLost`` behind ``e`` (a collective of this job that failed because a peer is
    gone: in a chunk's gather, a barrier, an Orbax save), if it is one."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, PeerLost):
            return e
        text = str(e)
        if any(sign in text for sign in LOST_PEER_SIGNS):
            first = text.strip().splitlines()[0][:200]
            return PeerLost(
                f"another process of the job stopped ({where()} saw: {first}); the last "
                "checkpoint is kept"
            )
        e = e.__cause__ or e.__context__
    return None


def collective(fn: Callable[..., Any], *args) -> Any:
    """``fn(*args)``, a collective over the processes; a peer gone turns into ``PeerLost``."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001  gloo/XLA raise ValueError or XlaRuntimeError
        lost = lost_peer(e) if is_multiprocess() else None
        if lost is not None:
            raise lost from None
        raise


def gather(tree: Any) -> Any:
    """``tree`` (arrays split over the run axis) as numpy arrays of every run, on every process."""
    import jax

    if not is_multiprocess():
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return collective(lambda t: multihost_utils.process_allgather(t, tiled=True), tree)


def agree(primary_says: bool, anyone_says: bool) -> tuple[bool, bool]:
    """``(process 0's primary_says, whether any process says anyone_says)``: the same answer on
    every process (save now, stop now)."""
    if not is_multiprocess():
        return primary_says, anyone_says
    import numpy as np
    from jax.experimental import multihost_utils

    flags = collective(
        multihost_utils.process_allgather, np.asarray([primary_says, anyone_says], np.int32)
    )
    flags = np.asarray(flags).reshape(-1, 2)
    return bool(flags[0, 0]), bool(flags[:, 1].any())


def barrier(name: str) -> None:
    """Wait until every process of the job reaches ``name`` (nothing in one process)."""
    if is_multiprocess():
        from jax.experimental import multihost_utils

        collective(multihost_utils.sync_global_devices, name)


def _share_text(text: str) -> str:
    """Process 0's ``text`` on every process."""
    import numpy as np
    from jax.experimental import multihost_utils

    data = text.encode()[:TEXT_BYTES]
    buffer = np.zeros(TEXT_BYTES, np.uint8)
    buffer[: len(data)] = np.frombuffer(data, np.uint8)
    length = np.asarray([len(data)], np.int32)
    buffer, length = collective(multihost_utils.broadcast_one_to_all, (buffer, length))
    return bytes(np.asarray(buffer)[: int(np.asarray(length)[0])]).decode(errors="replace")


SHARED_ERRORS = {"usage": UsageError, "config": ConfigError, "busy": RunFolderBusy}


def on_primary(fn: Callable[[], Any]) -> Any:
    """``fn()`` run on process 0 only; its bad-input error (``UsageError``, ``ConfigError``,
    ``RunFolderBusy``) is raised on every process, and its result (a folder, a lock: anything
    whose ``str`` says it) is ``str``-shared: the other processes get that text."""
    if not is_multiprocess():
        return fn()
    result, error, kind = None, None, "ok"
    if is_primary():
        try:
            result = fn()
        except tuple(SHARED_ERRORS.values()) as e:
            error = e
            kind = next(k for k, cls in SHARED_ERRORS.items() if isinstance(e, cls))
    kind = _share_text(kind)
    text = _share_text(str(error) if error is not None else str(result) if result else "")
    if kind != "ok":
        if error is not None:
            raise error
        raise SHARED_ERRORS[kind](text)
    return result if is_primary() else text


def check_runs_split(runs: int, devices: int, processes: int, what: str) -> None:
    """``UsageError`` when ``runs`` (cells x seeds of one compiled group) cannot be split evenly
    over the job's ``devices``: a job of several processes must give each a share."""
    if processes > 1 and runs % devices:
        fits = -(-runs // devices) * devices
        raise UsageError(
            f"{what}: {runs} runs cannot be split over the {devices} devices of {processes} "
            f"processes; make cells x seeds a multiple of {devices} (for example {fits} runs), or "
            "run fewer processes"
        )


def check_job_split(counts: list[int], what: str) -> None:
    """``check_runs_split`` for each compiled group's run count, in this job."""
    if not is_multiprocess():
        return
    import jax

    for runs in counts:
        check_runs_split(runs, jax.device_count(), jax.process_count(), what)
