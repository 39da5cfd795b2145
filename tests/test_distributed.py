"""Several processes, one job (``pse_jax.distributed``): the launch options and their errors, and
a sweep trained by 2 CPU processes (1 device each) that equals the same sweep in one process.
``-m slow``: a killed process stops the job with one line, resume goes on with 2 processes or
with 1, and a folder another job trains is refused on every process."""

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pse_jax import distributed
from pse_jax.distributed import Launch, resolve, split_launch
from pse_jax.errors import UsageError

SWEEP = [
    "env=wildlife",
    "env.noise=0,3",
    "seeds=4",
    "pse=none",
    "alg.num_envs=4",
    "alg.rollout_len=25",
    "alg.update_epochs=1",
    "alg.hidden=[16,16]",
    "log_every=2",
    "checkpoint_every=0",
    "progress=false",
]


# ----------------------------------------------------------------------------------------------
# Launch options (no process started)
# ----------------------------------------------------------------------------------------------


def test_launch_options_leave_the_command_line_before_it_is_composed():
    rest, options = split_launch(["env=wildlife", "dist.process_id=1", "seeds=4", "dist.timeout=9"])
    assert rest == ["env=wildlife", "seeds=4"]
    assert options == {"process_id": "1", "timeout": "9"}
    with pytest.raises(UsageError, match="dist.port=1 is not a launch option"):
        split_launch(["dist.port=1"])
    with pytest.raises(UsageError, match="dist.process_id is given twice"):
        split_launch(["dist.process_id=0", "dist.process_id=1"])


@pytest.mark.parametrize(
    "options, message",
    [
        ({"num_processes": "2", "process_id": "2", "coordinator": "h:1"}, "not below"),
        ({"num_processes": "2"}, "dist.coordinator, dist.process_id missing"),
        ({"num_processes": "2", "process_id": "0", "coordinator": "node"}, "is not HOST:PORT"),
        ({"num_processes": "2", "process_id": "0", "coordinator": "h:99999"}, "is not HOST:PORT"),
        ({"num_processes": "two", "process_id": "0", "coordinator": "h:1"}, "not a whole number"),
        ({"num_processes": "0", "process_id": "0", "coordinator": "h:1"}, "at least 1"),
        ({"timeout": "0"}, "dist.timeout=0 must be at least 1"),
    ],
)
def test_inconsistent_launch_options_are_refused(options, message):
    with pytest.raises(UsageError, match=message):
        resolve(options, environ={})


def test_the_launcher_turns_multi_process_mode_on_only_for_several_tasks():
    assert resolve({}, environ={}) == Launch()
    # sbatch's batch step and a one-task srun run as one process
    assert resolve({}, environ={"SLURM_NTASKS": "8", "SLURM_PROCID": "0"}).num_processes == 1
    assert resolve({}, environ={"SLURM_STEP_NUM_TASKS": "1"}).num_processes == 1
    slurm = resolve({}, environ={"SLURM_STEP_NUM_TASKS": "4", "SLURM_PROCID": "3"})
    assert (slurm.num_processes, slurm.process_id, slurm.coordinator) == (4, 3, None)
    mpi = resolve({}, environ={"OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "1"})
    assert (mpi.num_processes, mpi.process_id, mpi.source) == (2, 1, "Open MPI")
    explicit = resolve(
        {"coordinator": "10.0.0.1:1234", "num_processes": "2", "process_id": "1", "timeout": "5"},
        environ={"SLURM_STEP_NUM_TASKS": "4", "SLURM_PROCID": "3"},
    )
    assert explicit == Launch(2, 1, "10.0.0.1:1234", 5, "dist.* options")


def test_an_unreachable_coordinator_is_one_line_after_the_timeout():
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(UsageError, match=f"cannot reach the coordinator 127.0.0.1:{port} within"):
        distributed.wait_for_coordinator(f"127.0.0.1:{port}", timeout=1.0, sleep=0.1)
    assert 0.9 < time.monotonic() - start < 10


def test_a_run_count_the_devices_cannot_divide_is_refused_in_a_job_of_several():
    distributed.check_runs_split(3, devices=1, processes=1, what="seeds")  # one process: as today
    distributed.check_runs_split(8, devices=4, processes=2, what="seeds")
    with pytest.raises(UsageError, match=r"6 runs cannot be split over the 4 devices of 2 proc"):
        distributed.check_runs_split(6, devices=4, processes=2, what="the sweep")


# ----------------------------------------------------------------------------------------------
# Jobs of several processes
# ----------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(devices: int) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start_job(
    args: list[str], processes: int, logs: Path, devices: int = 1, command: str = "sweep"
) -> list:
    """``python -m pse_jax.<command> args`` as a job of ``processes`` processes (one: no
    dist.*), each with ``devices`` forced host devices."""
    port = free_port()
    procs = []
    for i in range(processes):
        launch = (
            [f"dist.coordinator=127.0.0.1:{port}", f"dist.num_processes={processes}"]
            + [f"dist.process_id={i}", "dist.timeout=120"]
            if processes > 1
            else []
        )
        log = open(logs.parent / f"{logs.name}.p{i}.log", "w")
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", f"pse_jax.{command}", *args, *launch],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=child_env(devices),
                text=True,
            )
        )
    return procs


def wait_job(procs: list, timeout: float = 400) -> list[int]:
    deadline = time.monotonic() + timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(1, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise AssertionError("the job hung") from None
    return codes


def read_log(logs: Path, i: int) -> str:
    return (logs.parent / f"{logs.name}.p{i}.log").read_text()


def metrics(folder: Path) -> dict:
    """Every cell's metrics rows without the wall clock (the only column timing changes)."""
    cells = {}
    for cell in sorted((folder / "cells").iterdir()):
        with open(cell / "metrics.csv") as f:
            cells[cell.name] = [
                {k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)
            ]
    return cells


def files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if "groups" not in p.parts)


@pytest.fixture(scope="module")
def two_and_one(tmp_path_factory):
    """The sweep as 2 processes of 1 device, and in one process with 2 devices, side by side."""
    root = tmp_path_factory.mktemp("dist")
    args = [*SWEEP, "total_steps=800", "log_every=4", "checkpoint_every=600"]  # saved at the end
    two = start_job([*args, f"out={root / 'two'}"], 2, root / "two")
    one = start_job([*args, f"out={root / 'one'}"], 1, root / "one", devices=2)
    return root, wait_job(two), wait_job(one)


def test_two_processes_train_the_sweep_one_process_trains(two_and_one):
    root, two_codes, one_codes = two_and_one
    assert two_codes == [0, 0] and one_codes == [0], read_log(root / "two", 1)
    # bit for bit: the runs are split over 2 devices either way; one process of 1 device
    # agrees to float32 rounding only (docs/cluster.md)
    assert metrics(root / "two") == metrics(root / "one")
    assert len(metrics(root / "two")["env.noise=0"]) == 4 * 8  # 4 seeds x 8 updates
    assert files(root / "two") == files(root / "one")  # the folder looks like one process's
    # process 0 says what it does, the other prints nothing of its own
    assert "sharded over 2 devices of 2 processes" in read_log(root / "two", 0)
    assert "pse_jax" not in read_log(root / "two", 1)
    # launch options are not config: no cell, config or sweep record names them
    for text in [(root / "two" / "sweep.yaml").read_text()] + [
        p.read_text() for p in (root / "two" / "cells").glob("*/config.yaml")
    ]:
        assert "dist" not in yaml.safe_load(text) and "dist." not in text


def test_a_job_of_several_refuses_runs_its_devices_cannot_divide(tmp_path):
    odd = [a for a in SWEEP if not a.startswith(("seeds=", "env.noise="))] + ["seeds=3"]
    procs = start_job([*odd, "env.noise=0,3,6", f"out={tmp_path / 'odd'}"], 2, tmp_path / "o")
    one = start_job([*odd, f"out={tmp_path / 'one'}"], 2, tmp_path / "t", command="train")
    assert wait_job(procs, timeout=120) == [2, 2] and wait_job(one, timeout=120) == [2, 2]
    for i in range(2):
        assert "9 runs cannot be split over the 2 devices of 2 processes" in read_log(
            tmp_path / "o", i
        )
        assert "3 runs cannot be split" in read_log(tmp_path / "t", i)
    assert not (tmp_path / "odd").exists() and not (tmp_path / "one").exists()


# ----------------------------------------------------------------------------------------------
# Slow: lost processes, resume, locks
# ----------------------------------------------------------------------------------------------


def wait_for_rows(folder: Path, rows: int, procs: list, timeout: float = 300) -> None:
    """Until the first cell's metrics.csv holds ``rows`` rows (the job trains)."""
    path = folder / "cells" / "env.noise=0" / "metrics.csv"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(path.read_text().splitlines()) - 1 >= rows:
            return
        assert all(p.poll() is None for p in procs), "the job ended early"
        time.sleep(0.5)
    raise AssertionError(f"no {rows} rows in {path} after {timeout} s")


@pytest.mark.slow
def test_a_killed_process_stops_the_job_and_resume_ends_as_the_uninterrupted_job(tmp_path):
    args = [*SWEEP, "total_steps=4000"]  # 40 updates
    whole = start_job([*args, f"out={tmp_path / 'whole'}"], 2, tmp_path / "whole")
    assert wait_job(whole) == [0, 0]

    cut = tmp_path / "cut"
    job = start_job([*args, f"out={cut}"], 2, tmp_path / "a")
    wait_for_rows(cut, 4 * 6, job)
    job[1].kill()  # SIGKILL: no word from it
    start = time.monotonic()
    (code,) = wait_job(job[:1], timeout=200)
    assert code == 3 and time.monotonic() - start < 60  # JAX's heartbeat is 100 s: no hang
    errors = [line for line in read_log(tmp_path / "a", 0).splitlines() if line.startswith("error")]
    assert len(errors) == 1 and "another process of the job stopped" in errors[0]

    # the same number of processes goes on from the last checkpoint; SIGTERM stops both
    # after the same chunk and keeps it
    job = start_job([f"resume={cut}", "progress=false"], 2, tmp_path / "b")
    wait_for_rows(cut, 4 * 24, job)
    for p in job:
        p.send_signal(signal.SIGTERM)
    assert wait_job(job) == [143, 143]
    assert "resuming from update" in read_log(tmp_path / "b", 0)
    # another number of processes (one, of 2 devices: the same split) finishes it
    job = start_job([f"resume={cut}", "progress=false"], 1, tmp_path / "c", devices=2)
    assert wait_job(job) == [0]
    assert metrics(cut) == metrics(tmp_path / "whole")


@pytest.mark.slow
def test_a_folder_another_job_trains_is_refused_on_every_process(tmp_path):
    args = [*SWEEP, "total_steps=40000", f"out={tmp_path / 'sw'}"]
    first = start_job(args, 1, tmp_path / "first")
    wait_for_rows(tmp_path / "sw", 4, first)
    second = start_job([f"resume={tmp_path / 'sw'}", "progress=false"], 2, tmp_path / "second")
    try:
        assert wait_job(second, timeout=120) == [2, 2]
    finally:
        first[0].kill()
    for i in range(2):
        assert "is being trained by another process" in read_log(tmp_path / "second", i)


@pytest.mark.slow
def test_train_as_a_job_of_two_processes_is_the_run_of_one_process(tmp_path):
    args = [a for a in SWEEP if not a.startswith("env.noise=")] + ["total_steps=800"]
    two = start_job([*args, f"out={tmp_path / 'two'}"], 2, tmp_path / "two", command="train")
    one = start_job([*args, f"out={tmp_path / 'one'}"], 1, tmp_path / "one", 2, command="train")
    assert wait_job(two) == [0, 0] and wait_job(one) == [0], read_log(tmp_path / "two", 1)

    def rows(run):
        with open(run / "metrics.csv") as f:
            return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]

    assert rows(tmp_path / "two") == rows(tmp_path / "one") and len(rows(tmp_path / "one")) == 32
    assert "result (mean over 4 seeds" in read_log(tmp_path / "two", 0)
    assert "result" not in read_log(tmp_path / "two", 1)
