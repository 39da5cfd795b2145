"""An env from outside the package (``examples/gather_env.py``, declared as a ``pse_jax.envs``
entry point the way a user's ``pyproject.toml`` does) in every command: a package of its own in a
temporary folder on ``PYTHONPATH``, its metadata beside it, nothing installed. The default run
checks that the commands find it, and the one-line errors of a broken declaration; ``-m slow``
trains it and runs ``sweep``, ``evaluate``, ``render``, ``export``, ``quantify`` and ``stats`` on
it."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
XLA_LOG = re.compile(r"^[WIE]\d{4} ")  # absl-style lines of XLA's C++ logging
TINY = [
    "seeds=2",
    "total_steps=200",
    "alg.num_envs=4",
    "alg.rollout_len=25",
    "alg.update_epochs=1",
    "progress=false",
]


def own_package(folder: Path, declared: str = "gather = gather_env:make_gather") -> dict:
    """``examples/gather_env.py`` as an installed-looking package in ``folder``, with the entry
    point ``declared``; the environment variables that put it on the path."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / "examples" / "gather_env.py", folder / "gather_env.py")
    meta = folder / "gather_env-0.1.dist-info"
    meta.mkdir(exist_ok=True)
    (meta / "METADATA").write_text("Metadata-Version: 2.1\nName: gather-env\nVersion: 0.1\n")
    (meta / "entry_points.txt").write_text(f"[pse_jax.envs]\n{declared}\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(folder), str(ROOT), env.get("PYTHONPATH", "")])
    return env


def command(env: dict, module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", f"pse_jax.{module}", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=600,
    )


def test_the_commands_find_an_env_another_package_declares(tmp_path):
    env = own_package(tmp_path / "pkg")
    out = command(env, "train", "env=gather", "--help", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "gather" in out.stdout
    for option in ("env.size", "env.noise"):  # the factory's arguments, with their comments
        assert option in out.stdout, option
    assert "grid side, odd" in out.stdout


@pytest.mark.parametrize(
    "declared, message",
    [
        ("gather = no_such_module:make", "env 'gather': cannot load its factory"),
        ("gather = gather_env:MAX_NOISE", "is not callable"),
        ("wildlife = gather_env:make_gather", "has the name of a built-in env"),
        (
            "gather = gather_env:make_params",
            "returned a GatherParams, not an envs.core.Environment",
        ),
    ],
)
def test_a_broken_declaration_is_one_line(tmp_path, declared, message):
    env = own_package(tmp_path / "pkg", declared)
    name = declared.split(" = ")[0]
    out = command(env, "train", f"env={name}", f"out={tmp_path / 'run'}", cwd=tmp_path)
    assert out.returncode == 2, out.stderr[-3000:]
    # (XLA's own log lines aside: the test suite's shared compilation cache makes them)
    errors = [ln for ln in out.stderr.splitlines() if ln.strip() and not XLA_LOG.match(ln)]
    assert len(errors) == 1 and message in errors[0], out.stderr[-3000:]
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_an_env_of_another_package_runs_through_every_command(tmp_path):
    env = own_package(tmp_path / "pkg")
    run = tmp_path / "run"
    steps = [
        ("train", "env=gather", f"out={run}", *TINY),
        ("evaluate", str(run), "episodes=4"),
        ("render", str(run), "--out", str(tmp_path / "episode.gif")),
        ("render", str(run), "--out", str(tmp_path / "strip.png"), "--frames", "3"),
        ("export", str(run), "--out", str(tmp_path / "export")),
        ("quantify", "env=gather", "levels=[0,6]", "num_samples=8", "samples=8", "permutations=20"),
        ("sweep", "env=gather", "env.noise=0,6", "pse=none", f"out={tmp_path / 'sweep'}", *TINY),
        ("stats", str(tmp_path / "sweep"), "--out", str(tmp_path / "stats")),
    ]
    for module, *args in steps:
        out = command(env, module, *args, cwd=tmp_path)
        assert out.returncode == 0, (module, out.stderr[-3000:])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env"] == "gather" or "gather" in json.dumps(summary)
    for path in (
        "episode.gif",
        "strip.png",
        "export/policy.jax",
        "sweep/table.md",
        "stats/table.md",
    ):
        assert (tmp_path / path).stat().st_size > 0, path
    quantified = next(tmp_path.glob("quantify/gather-*/table.json"))
    assert quantified.stat().st_size > 0
