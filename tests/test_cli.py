"""The CLI end to end: run folder contents, resume equals an uninterrupted run,
Ctrl-C, bad input."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from pse_jax.train import main

TINY = [
    "alg.num_envs=4",
    "alg.rollout_len=25",
    "alg.update_epochs=2",
    "seeds=2",
    "progress=false",
    "log_every=1",
]


def _rows(path, timing=False):
    """metrics.csv's rows; without ``wall_time_s`` (the clock, which no rerun repeats)
    unless ``timing``."""
    with open(path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return rows if timing else [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The README's command as a user runs it (a process of its own, default job on a tiny budget):
    an uninterrupted run of 3 updates (a checkpoint after every update, the last two kept); and a
    copy of it as a run stopped after update 2 (its last checkpoint and summary gone, the rows of
    update 3 still in its CSV), then resumed to the same budget in this process."""
    import shutil

    root = tmp_path_factory.mktemp("runs")
    full, part = root / "full", root / "part"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pse_jax.train",
            "env=wildlife",
            "total_steps=300",
            "checkpoint_every=0",
            f"out={full}",
            *TINY,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-6000:]
    (root / "stdout.txt").write_text(proc.stdout)
    shutil.copytree(full, part)
    shutil.rmtree(part / "checkpoints" / "3")
    (part / "summary.json").unlink()
    assert main([f"resume={part}"]) == 0
    return full, part


def test_cli_end_to_end(two_runs):
    full, _ = two_runs
    stdout = (full.parent / "stdout.txt").read_text()
    assert "run folder" in stdout and "summary.json" in stdout
    for name in ("config.yaml", "metrics.csv", "curves.png", "summary.json", "checkpoints"):
        assert (full / name).exists(), name
    summary = json.loads((full / "summary.json").read_text())
    assert (
        summary["seeds"] == 2 and summary["updates"] == 3 and summary["env_steps_per_seed"] == 300
    )
    assert summary["task_metric"] == "capture"
    assert summary["software"]["jax"] == jax.__version__ and summary["software"]["backend"] == "cpu"
    assert "rounded up" not in stdout  # 300 steps are 3 whole updates of 4 x 25
    commit = summary["software"]["commit"]  # the checkout's commit (None outside a git checkout)
    assert commit is None or (len(commit) == 40 and isinstance(summary["software"]["dirty"], bool))
    for key in ("episode_return", "capture", "episode_length"):
        assert len(summary["final"][key]["per_seed"]) == 2
        assert key in summary["random_policy"]
    assert summary["compile_time_s"] > 0 and summary["env_steps_per_s"] > 0
    rows = _rows(full, timing=True)
    assert len(rows) == 2 * 3
    assert {
        "seed",
        "update",
        "env_steps",
        "wall_time_s",
        "episode_return",
        "capture",
        "pg_loss",
        "value_loss",
        "consistency",
        "consistency_weight",
    } <= set(rows[0])
    # the group's training clock: shared by the seeds of an update, growing with the updates
    clock = {int(r["update"]): float(r["wall_time_s"]) for r in rows}
    assert all(float(r["wall_time_s"]) == clock[int(r["update"])] for r in rows)
    assert 0 < clock[1] < clock[2] < clock[3] <= summary["train_time_s"] + 1e-3


# tests/test_sharding.py shards the same runs over two devices in the default suite
@pytest.mark.slow
def test_cli_shards_seeds_over_devices(tmp_path):
    env = dict(
        os.environ,
        XLA_FLAGS=(
            os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
        ).strip(),
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pse_jax.train",
            "total_steps=100",
            f"out={tmp_path / 'run'}",
            *TINY,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert "seeds sharded over 2 devices" in proc.stdout
    assert (tmp_path / "run" / "summary.json").exists()


def test_resume_matches_uninterrupted_run(two_runs):
    full, part = two_runs
    a, b = _rows(full), _rows(part)
    assert len(a) == len(b) == 6
    for x, y in zip(a, b):
        assert x["episode_return"] == y["episode_return"] and x["pg_loss"] == y["pg_loss"]


def test_a_resumed_run_sums_its_segments_timings(two_runs):
    """``part`` trained in two processes: its summary's times and rate cover both segments."""
    _, part = two_runs
    summary = json.loads((part / "summary.json").read_text())
    assert summary["segments"] == 2
    assert summary["env_steps_per_s"] * summary["train_time_s"] == pytest.approx(
        3 * 100 * 2
    )  # every update, seed
    assert summary["wall_time_s"] == pytest.approx(
        summary["train_time_s"] + summary["compile_time_s"]
    )


def _copy(run, tmp_path):
    import shutil

    return Path(shutil.copytree(run, tmp_path / run.name))


def _files(run):
    return {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}


def test_resuming_a_finished_run_changes_nothing(two_runs, tmp_path, capsys):
    run = _copy(two_runs[0], tmp_path)  # a finished run moved elsewhere
    before = _files(run)
    assert main([f"resume={run}"]) == 0
    assert _files(run) == before  # config, metrics, curves and the summary's timings as they were
    printed = capsys.readouterr().out  # the paths of where it is now, not where it was trained
    assert f"summary    {run / 'summary.json'}" in printed
    assert f"checkpoint {run / 'checkpoints'}" in printed and str(two_runs[0]) not in printed


@pytest.mark.parametrize(
    "damage, message",
    [
        (["total_steps=100"], "it has done 3 updates"),
        ("checkpoints", "its checkpoints/ folder is missing"),
        (
            ("alg", "lr", 0.5),
            "its config.yaml says alg.lr=0.5 but its checkpoint was trained with alg.lr=0.0007",
        ),
        (("env", "noise", 9.0), "says env.noise=9.0 but its checkpoint was trained with"),
        (("env", "size", 9), "says env.size=9 but its checkpoint was trained with env.size=7"),
    ],
)
def test_resume_refusals_leave_the_run_as_it_was(damage, message, two_runs, tmp_path, capsys):
    """Refused in one line, before anything is read or written: a budget below what was done, a
    folder whose checkpoints are gone, and a config.yaml edited by hand (a resume trains what the
    checkpoint was trained with, or nothing)."""
    import shutil

    import yaml

    run = _copy(two_runs[0], tmp_path)
    if damage == "checkpoints":
        shutil.rmtree(run / "checkpoints")
        damage = []
    elif isinstance(damage, tuple):  # the config.yaml edited by hand
        section, key, value = damage
        conf = yaml.safe_load((run / "config.yaml").read_text())
        conf[section][key] = value
        (run / "config.yaml").write_text(yaml.safe_dump(conf))
        damage = []
    before = _files(run)
    assert main([f"resume={run}", *damage]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert _files(run) == before


def test_a_busy_run_folder_is_refused(two_runs, tmp_path, capsys):
    from pse_jax.runs import RunFolder

    run = _copy(two_runs[0], tmp_path)
    assert not (run / ".lock").exists()  # the run that made it left no lock file
    held = RunFolder(run).lock()  # as a training process holds it
    try:
        assert main([f"resume={run}", "total_steps=400"]) == 2
        assert f"is being trained by another process (pid {os.getpid()})" in (
            capsys.readouterr().err
        )
    finally:
        held.close()
    assert len(_rows(run)) == 6 and not (run / ".lock").exists()
    RunFolder(run).lock().close()  # free again once released


def test_out_that_is_not_a_run_folder_is_refused(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.yaml").write_text("my own\n")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("x")
    (tmp_path / "a_file").write_text("x")
    for out, message in [
        (mine, "already holds a run"),
        (tmp_path / "notes", "is not empty (not a run folder)"),
        (tmp_path / "a_file", "is a file"),
        (tmp_path / "a_file" / "sub", "cannot create"),
    ]:
        assert main([f"out={out}", *TINY]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert (mine / "config.yaml").read_text() == "my own\n" and len(list(tmp_path.iterdir())) == 3


def test_out_a_read_only_folder_is_one_line(tmp_path, capsys, monkeypatch):
    """``out=`` a folder this user cannot write in (faked: root ignores chmod) is refused before
    anything is compiled, not with a PermissionError traceback at the first file."""
    import tempfile

    def read_only(*args, dir=None, **kwargs):
        raise PermissionError(13, "Permission denied", str(dir))

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    out = tmp_path / "ro"
    out.mkdir()
    assert main([f"out={out}", *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: cannot write in the run folder {out}: Permission denied"], err


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param("data", marks=pytest.mark.slow),
        "manifest",
        pytest.param("stray", marks=pytest.mark.slow),
    ],
)
def test_a_corrupt_latest_checkpoint_falls_back_to_the_one_before(
    damage, two_runs, tmp_path, capsys
):
    """``full`` keeps checkpoints 2 and 3; the latest's data files (or its manifest) truncated
    to 0 bytes, or a stray empty ``checkpoints/999`` beside a deleted 3: resume warns, retrains
    update 3 from checkpoint 2, saves it as the latest checkpoint (the unreadable one removed) and
    ends as it was; with both damaged it is one line and a non-zero exit."""
    from pse_jax.runs import RunFolder

    full, _ = two_runs
    run = _copy(full, tmp_path)
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [
        2,
        3,
    ]
    pattern = "**/d/*" if damage == "data" else "**/manifest.ocdbt"
    if damage == "stray":
        shutil.rmtree(run / "checkpoints" / "3")
        (run / "checkpoints" / "999").mkdir()
    for f in (run / "checkpoints" / "3" / "state").glob(pattern):
        f.write_bytes(b"")
    (run / "summary.json").unlink()  # so that resume has update 3 to redo
    assert main([f"resume={run}"]) == 0
    err = capsys.readouterr().err
    bad = "999" if damage == "stray" else "3"
    assert f"warning: checkpoint update {bad}" in err and "resuming from update 2 instead" in err
    assert _rows(run) == _rows(full)
    import orbax.checkpoint as ocp

    manager = RunFolder(run).checkpoint_manager()
    assert manager.latest_step() == 3  # the last update is the latest checkpoint, and it reads
    manager.restore(3, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    manager.close()
    if damage == "manifest":
        for step in ("2", "3"):
            for f in (run / "checkpoints" / step / "state").glob(pattern):
                f.write_bytes(b"")
        (run / "summary.json").unlink()
        assert main([f"resume={run}"]) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "no checkpoint in" in err[0] and "can be read" in err[0], err


def test_compare_draws_one_figure_and_a_table(two_runs, tmp_path, capsys):
    from pse_jax.compare import main as compare

    fig = tmp_path / "cmp.png"
    assert compare([str(p) for p in two_runs] + ["--out", str(fig)]) == 0
    out = capsys.readouterr().out
    assert fig.stat().st_size > 0
    assert compare([str(p) for p in two_runs] + ["--out", str(fig)]) == 2  # it exists
    assert "exists: pass --overwrite" in capsys.readouterr().err
    assert compare([str(p) for p in two_runs] + ["--out", str(fig), "--overwrite"]) == 0
    capsys.readouterr()
    assert "full" in out and "part" in out and "random policy" in out
    assert compare([str(tmp_path)]) == 2  # not a run folder
    assert (
        compare([str(p) for p in two_runs] + ["--out", str(tmp_path / "missing" / "cmp.png")]) == 2
    )
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_default_job_learns(tmp_path):
    """The README's first command: PSE-MAPPO on wildlife, default budget, clearly above random."""
    out = tmp_path / "default"
    proc = subprocess.run(
        [sys.executable, "-m", "pse_jax.train", "env=wildlife", f"out={out}", "progress=false"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final"]["capture"]["mean"] > summary["random_policy"]["capture"] + 0.3
    assert (
        summary["final"]["episode_length"]["mean"]
        < 0.3 * summary["random_policy"]["episode_length"]
    )


@pytest.mark.parametrize(
    "sent, status, said",
    [
        (signal.SIGINT, 130, "interrupted"),
        pytest.param(signal.SIGTERM, 143, "terminated (SIGTERM)", marks=pytest.mark.slow),
    ],
)
def test_ctrl_c_keeps_the_last_checkpoint(tmp_path, sent, status, said):
    """Ctrl-C, and SIGTERM (what a scheduler sends) alike: the chunk running finishes, the last
    chunk is checkpointed, and the command says how to resume."""
    out = tmp_path / "run"
    # a budget it cannot finish before the signal (tiny updates take milliseconds)
    # (plain MAPPO: what is tested is the signal handling, and its program
    # compiles in half the time)
    cmd = [
        sys.executable,
        "-m",
        "pse_jax.train",
        "pse=none",
        "total_steps=100000000",
        f"out={out}",
        *TINY,
    ]
    # PYTHONFAULTHANDLER: a run stuck before its first chunk prints every thread's stack on SIGABRT;
    # stderr goes to a file, not a pipe: a child that fills a pipe no one reads yet would block
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr, text=True, env=env)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (out / "metrics.csv").exists() and proc.poll() is None:
            time.sleep(0.5)
        if not (out / "metrics.csv").exists():
            proc.send_signal(signal.SIGABRT)
            proc.wait(timeout=60)
            pytest.fail(
                f"no metrics.csv row in 300 s (exit {proc.returncode}); its stderr:\n"
                f"{log.read_text()[-6000:]}"
            )
        time.sleep(1.0)
        proc.send_signal(sent)
        proc.wait(timeout=120)
    finally:  # a run that outlived the test would train on (its budget is 1e8 steps)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = log.read_text()
    assert proc.returncode == status, err
    assert f"{said}: continue with" in err and f"resume={out}" in err
    steps = [int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps, "no checkpoint left"
    # every row up to the checkpoint is there (a resume cuts the CSV back to it: two_runs)
    updates = {int(r["update"]) for r in _rows(out)}
    assert set(range(1, max(steps) + 1)) <= updates


@pytest.mark.parametrize(
    "args, message",
    [
        (["env=nope"], "unknown env 'nope'"),
        (["alg=nope"], "unknown alg 'nope'"),
        (["pse=nope"], "unknown pse 'nope'"),
        (["total_steps=-5"], "total_steps must be a positive"),
        (["seeds=0"], "seeds must be a positive"),
        (["env.noise=12"], "noise level must be in [0, 9]"),
        (["env.size=6"], "grid size must be odd"),
        (["env.slip=sideways"], "unknown slip mode"),
        (["env.group=c8"], "unknown group 'c8'"),
        (["env=cooperative_navigation", "env.noise=-1"], "noise intensity must be >= 0"),
        (["env=predator_prey", "env.noise_var=-2"], "noise variance must be >= 0"),
        (["alg.lr=fast"], "Value 'fast' of type 'str' could not be converted to Float"),
        (["alg.bogus=1"], "unknown option alg.bogus: (the alg options: activation,"),
        (["alg.lrr=1"], "unknown option alg.lrr: did you mean alg.lr?"),
        (["totl_steps=5"], "unknown option totl_steps: did you mean total_steps?"),
        (["seeds=true"], "could not be converted to Integer"),
        (["progress=maybe"], "is not a valid bool"),
        (["logger=mlflow"], "logger must be one of csv, tensorboard, wandb, got 'mlflow'"),
        (["total_steps=2.5"], "total_steps must be a positive whole number"),
        (["alg.hidden=wide"], "alg.hidden"),
        (["pse.schedule=zigzag"], "unknown consistency schedule"),
        (["pse.ratio=both"], "unknown pse.ratio 'both'"),
        (["pse.weight=adaptive", "pse.fade=2"], "pse.fade must be in [0, 1]"),
        (["pse.images=0"], "pse.images must be 'all' or a whole number >= 1"),
        (["pse.images=two"], "pse.images must be 'all' or a whole number >= 1"),
        (["pse.images=4"], "pse.images=4 exceeds the group's 3 non-identity elements (|G| = 4)"),
        (["pse.images=1", "pse.ratio=transformed"], "pse.ratio=transformed needs pse.images=all"),
        (["pse.floor=1"], "pse.floor must be in [0, 1)"),
        (["alg=qmix", "pse.replay=disk"], "unknown pse.replay 'disk'"),
        (["pse=da", "pse.weight=adaptive"], "pse.weight=adaptive needs pse=pse"),
        (["alg.num_envs=2", "alg.rollout_len=10"], "measures on pse.measure_samples=32 steps"),
        (["env.obs=pixels"], "unknown wildlife observation 'pixels'"),
        (["alg.network=mpn"], "alg.network=mpn needs the agent graph"),
        (["resume=/definitely/not/here"], "cannot resume"),
        (["total_steps=inf"], "total_steps must be a positive whole number"),
        (["seeds=100000", "total_steps=2000"], "the learner states would take about"),
        (["env.group=trivial"], "pse=pse needs a group with more than one element"),
        (["pse=da", "pse.group=trivial"], "pse=da needs a group with more than one element"),
        (["alg.lr=-1"], "lr must be a finite number > 0"),
        (["alg=qmix", "alg.lr=0"], "lr must be a finite number > 0"),
        (
            ["env.obs=egocentric", "alg.network=rpp", "alg.rpp_penalty=-1"],
            "rpp_penalty must be a finite number >= 0",
        ),
        (["alg.network=rpp"], "alg.network=rpp needs the agent graph"),
        (["pse.trust=nearby"], "unknown pse.trust 'nearby'"),
        (["pse=da", "pse.trust=local"], "pse.trust=local needs pse=pse with pse.weight=adaptive"),
        (["pse.weight=0.1", "pse.trust=local"], "pse.trust=local needs pse=pse with"),
        (["alg=qmix", "pse.trust=local"], "pse.trust=local is built for MAPPO"),
        (["alg.gamma=2"], "gamma must be in (0, 1]"),
        (["alg.clip_eps=-1"], "clip_eps must be a finite number > 0, got -1"),
        (["alg.max_grad_norm=0"], "max_grad_norm must be a finite number > 0, got 0"),
        (["alg.ent_coef=-5"], "ent_coef must be a finite number >= 0, got -5"),
        (["alg.gae_lambda=1.5"], "gae_lambda must be in [0, 1], got 1.5"),
        (["alg=qmix", "alg.eps_end=0.5", "alg.eps_start=0.1"], "eps_end (0.5) must be at most"),
        (["alg=maddpg", "alg.tau=0"], "tau must be in (0, 1], got 0"),
        (["alg=maddpg", "alg.gamma=0"], "gamma must be in (0, 1]"),
        (["alg.hidden=[0]"], "hidden widths must be whole numbers >= 1"),
        (["alg.hidden=[-5]"], "hidden widths must be whole numbers >= 1"),
        (["alg.num_minibatches=5000"], "num_minibatches (5000) exceeds"),
        (["seed=abc"], "could not be converted to Integer"),
        (["seed=-1"], "seed must be a whole number >= 0, got -1"),
        (["out=/tmp/résumé"], "quote a value with spaces or non-ASCII letters: \"out='...'\""),
        (["env.noise=0,3"], "several values make a grid, trained by python -m pse_jax.sweep"),
        (
            ["env.obs=egocentric", "env.group=d4", "alg.network=eqmpn", "alg.hidden=[60]"],
            "multiple of the group's 8",
        ),
    ],
)
def test_bad_input_exits_with_one_clear_line(args, message, capsys, tmp_path):
    assert main(args + [f"out={tmp_path / 'x'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("alg", ["mappo", pytest.param("qmix", marks=pytest.mark.slow)])
def test_a_diverging_run_stops_with_one_line_and_keeps_the_last_good_checkpoint(
    alg, tmp_path, capsys
):
    """``alg.lr=1e3`` turns the losses nan within a few updates: the run stops at the end of
    that chunk (exit 3, one line naming the update and the metric), writes no summary with a
    finite-looking return, keeps no checkpoint of the diverged state, and leaves the rows."""
    out = tmp_path / "run"
    tiny = [*TINY, "pse=none"] if alg == "mappo" else [*_off_policy_tiny("qmix"), "log_every=5"]
    argv = ["alg.lr=1e3", "total_steps=4000", f"out={out}", *tiny] + (
        ["alg.num_envs=8"] if alg == "mappo" else []
    )
    assert main(argv) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: training diverged at update "), err
    assert not (out / "summary.json").exists()
    assert _rows(out), "the chunk that diverged is kept in metrics.csv"
    steps = [int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    first_bad = int(err[0].split("update ")[1].split()[0])
    assert all(s < first_bad for s in steps)


def test_first_fault_skips_episode_metrics_and_updates_without_gradient_steps():
    from pse_jax.chunks import PARAMS_FINITE, first_fault

    nan = float("nan")
    base = {
        "update": np.array([[1, 2, 3]] * 2),
        "env_steps": np.zeros((2, 3)),
        "episode_return": np.full((2, 3), nan),
        "capture": np.full((2, 3), nan),
    }
    assert first_fault({**base, "td_loss": np.ones((2, 3))}, ("capture",)) is None
    # before learning_starts the losses are nan by design; after, a nan is a fault
    losses = np.array([[nan, 1.0, 1.0], [nan, 1.0, np.inf]])
    steps = np.array([[0, 1, 1], [0, 1, 1]])
    assert first_fault({**base, "td_loss": losses, "gradient_steps": steps}, ("capture",)) == (
        2,
        1,
        "td_loss",
        np.inf,
    )
    assert first_fault({**base, "td_loss": losses}, ("capture",))[:3] == (0, 0, "td_loss")
    # a parameter that is no longer finite, even where no loss shows it
    flags = np.array([[True, False, False], [True, True, True]])
    assert first_fault({**base, PARAMS_FINITE: flags}, ("capture",))[:3] == (1, 0, "a parameter")


OFF_POLICY_TINY = {
    "qmix": ["alg=qmix", "alg.seq_len=10", "alg.burn_in=2", "alg.batch_size=4", "alg.grad_steps=1"],
    "maddpg": ["alg=maddpg", "alg.batch_size=32", "alg.grad_steps=1"],
}


def _off_policy_tiny(alg):
    return [
        *OFF_POLICY_TINY[alg],
        "alg.num_envs=4",
        "alg.rollout_len=25",
        "alg.buffer_size=2000",
        "alg.learning_starts=25",
        "seeds=2",
        "progress=false",
        "log_every=1",
    ]


@pytest.mark.slow  # QMIX's learner is tested in tests/test_offpolicy.py; the CLI path is MAPPO's
def test_qmix_from_the_cli(tmp_path):
    out = tmp_path / "q"
    assert (
        main(
            [
                "env=cooperative_navigation",
                "total_steps=200",
                f"out={out}",
                *_off_policy_tiny("qmix"),
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["alg"] == "qmix"
        and summary["updates"] == 2
        and summary["replay_buffer_bytes_per_seed"] > 0
    )
    rows = _rows(out)
    assert {"td_loss", "q_tot", "epsilon", "consistency", "landmarks_covered"} <= set(rows[0])


# MAPPO's resume equality (test_resume_matches_uninterrupted_run) stays in the default suite
@pytest.mark.slow
def test_off_policy_cli_resume_matches_uninterrupted_run(tmp_path):
    """Replay buffers are part of the checkpoint: a resumed MADDPG run continues exactly."""
    alg = "maddpg"
    tiny = _off_policy_tiny(alg)
    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["total_steps=300", f"out={full}", *tiny]) == 0
    assert main(["total_steps=200", f"out={part}", *tiny]) == 0
    assert main([f"resume={part}", "total_steps=300"]) == 0
    summary = json.loads((full / "summary.json").read_text())
    assert summary["alg"] == alg and summary["updates"] == 3
    # 2000 transitions of 3 agents' obs (104) and next obs, 2 global states (107),
    # actions, rewards, flags
    assert (
        2000 * (2 * 3 * 104 * 4 + 2 * 107 * 4)
        < summary["replay_buffer_bytes_per_seed"]
        < 2000 * 3500
    )
    a, b = _rows(full), _rows(part)
    assert len(a) == len(b) == 6
    for x, y in zip(a, b):
        assert (
            x["episode_return"] == y["episode_return"] and x["critic_loss"] == y["critic_loss"]
        ), (x, y)
    assert any(r["critic_loss"] != "nan" for r in a[2:])  # gradient steps ran after learning_starts


def test_replay_that_cannot_fit_is_refused(capsys, tmp_path):
    assert (
        main(["alg=maddpg", "alg.buffer_size=2000000000", "seeds=8", f"out={tmp_path / 'r'}"]) == 2
    )
    assert "lower alg.buffer_size or seeds" in capsys.readouterr().err


def test_the_memory_check_says_how_much_real_history_each_replay_option_keeps():
    from types import SimpleNamespace

    from envs import core
    from pse_jax.memory import replay_history
    from pse_jax.pse import PSEConfig

    env = core.make("wildlife", group="d4")  # |G| = 8
    cfg = lambda **pse: SimpleNamespace(buffer_size=80_000, num_envs=16, pse=PSEConfig(**pse))  # noqa: E731
    real = replay_history(cfg(mode="pse"), env)
    assert (
        "pse.replay=real" in real
        and "the last 5000 env steps per env" in real
        and "keep 625" in real
    )
    images = replay_history(cfg(mode="pse", replay="images"), env)
    assert (
        "the last 625 env steps per env" in images and "pse.replay=real would keep 5000" in images
    )
    assert replay_history(cfg(mode="none"), env) == ""
    assert replay_history(SimpleNamespace(pse=PSEConfig(mode="pse")), env) == ""  # MAPPO: no buffer


def test_a_config_error_found_while_building_the_learner_is_one_line_and_leaves_nothing(
    capsys, tmp_path
):
    out = tmp_path / "q"
    argv = [
        "env=cooperative_navigation",
        "env.actions=continuous",
        "alg=qmix",
        "alg.action_step=0.3",
        f"out={out}",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: action_step 0.3 does not divide the action range [-1.0, 1.0] evenly"]
    assert not out.exists()


@pytest.mark.parametrize(
    "text, message",
    [
        ("env: [unclosed\n", "is not valid YAML"),
        ("hello: 1\n", "has no env.name"),
        ("env: {name: wildlife}\nalg: {name: mappo}\n", "has no pse.mode"),
    ],
)
def test_resume_of_a_broken_config_is_one_line(text, message, capsys, tmp_path):
    (tmp_path / "config.yaml").write_text(text)
    assert main([f"resume={tmp_path}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert (tmp_path / "config.yaml").read_text() == text


def test_an_internal_error_keeps_its_traceback(monkeypatch, tmp_path):
    """Only configuration errors are usage errors: a plain ValueError from inside the code (a
    bug) is not turned into exit 2 and one line."""
    import functools

    import envs.core
    from envs.wildlife import make_wildlife

    @functools.wraps(make_wildlife)  # the same options, so that only the raise differs
    def broken(*args, **kwargs):
        raise ValueError("a bug, not a bad option")

    monkeypatch.setitem(envs.core._REGISTRY, "wildlife", (broken, None))
    with pytest.raises(ValueError, match="a bug"):
        main(["env=wildlife", f"out={tmp_path / 'x'}"])


@pytest.fixture(scope="module")
def jaxmarl_imported():
    """JaxMARL imported before capsys starts: its import (through jaxtyping) replaces sys.stderr,
    which would take the error line out of the capsys capture of a test that imports it first."""
    try:
        import jaxmarl  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.parametrize(
    "args, message",
    [
        (["levels=[0,12]"], "noise level must be in [0, 9], got 12.0"),
        (["levels=5"], "is not a ListConfig"),
        (["env=jaxmarl", "levels=[0]"], "env 'jaxmarl'"),
    ],
)
def test_quantify_bad_levels_are_one_line(args, message, jaxmarl_imported, capsys, tmp_path):
    from pse_jax import quantify

    if "env=jaxmarl" in args and not jaxmarl_imported:
        pytest.skip("jaxmarl is not installed")
    assert quantify.main(args + [f"out={tmp_path / 'q'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_render_of_a_folder_with_a_bogus_config_is_one_line(capsys, tmp_path):
    from pse_jax.render import main as render

    (tmp_path / "config.yaml").write_text("env: [unclosed\n")
    assert render([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not valid YAML" in err[0], err


def test_train_resume_of_a_sweep_cell_points_to_the_sweep(tmp_path, capsys):
    """A sweep's cell is trained with its compiled group (its checkpoints are the group's):
    ``train resume=`` it says so and gives the sweep's resume command, writing nothing."""
    cell = tmp_path / "sweep" / "cells" / "env.noise=0"
    cell.mkdir(parents=True)
    (tmp_path / "sweep" / "sweep.yaml").write_text("argv: []\n")
    (cell / "config.yaml").write_text("env: {name: wildlife}\n")
    assert main([f"resume={cell}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a cell of the sweep" in err[0], err
    assert f"python -m pse_jax.sweep resume={tmp_path / 'sweep'}" in err[0]
    assert sorted(p.name for p in cell.iterdir()) == ["config.yaml"]


# the run's own write fails mid-checkpoint when the look-ahead check is switched off
_WITHOUT_ROOM_CHECK = (
    "import sys; import pse_jax.runs as r; r._check_room = lambda *a: None; "
    "from pse_jax.train import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.mark.slow
@pytest.mark.parametrize("when", ["seen ahead", "mid-write"])
def test_a_full_disk_ends_the_run_with_one_error_line_and_exit_3(tmp_path, when):
    """A file-size limit (as ``ulimit -f``: what a full disk looks like to the writes) too small
    for a checkpoint: exit 3 and one line on stderr naming the file and the size the checkpoint
    needs, seen before the write or met by Orbax's writer threads (whose tracebacks are kept
    off the terminal); the run then resumes to its end."""
    import resource

    out = tmp_path / "run"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (100 * 1024, 100 * 1024))

    launch = ["-m", "pse_jax.train"] if when == "seen ahead" else ["-c", _WITHOUT_ROOM_CHECK]
    args = ["total_steps=300", f"out={out}", *TINY]
    # the limit would cut the suite's compilation cache entries short (JAX then warns on reading)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    proc = subprocess.run(
        [sys.executable, *launch, *args],
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=limit,
        env={**env, "JAX_ENABLE_COMPILATION_CACHE": "false"},
    )
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert len(err) == 1, proc.stderr[-3000:]
    assert err[0].startswith(f"error: no space left writing {out / 'checkpoints'}"), err[0]
    assert "the checkpoint needs about " in err[0] and "then resume" in err[0], err[0]
    again = subprocess.run(
        [sys.executable, "-m", "pse_jax.train", f"resume={out}"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert (out / "summary.json").exists()
