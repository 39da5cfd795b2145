"""``python -m pse_jax.sweep``: the grid, its compiled groups, the sweep folder, resume, and that a
cell is the run ``train`` makes of its config."""

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pse_jax import sweep
from pse_jax.experiment import UsageError, compose

TINY = [
    "seeds=2",
    "total_steps=200",
    "alg.num_envs=4",
    "alg.rollout_len=25",
    "alg.update_epochs=1",
    "log_every=1",
    "checkpoint_every=0",
    "progress=false",
]


def test_parse_splits_sweeps_from_fixed_overrides():
    fixed, swept = sweep.parse(
        ["env=wildlife", "env.noise=0,3,6", "pse=none,da", "alg.hidden=[8,8]", "seed=range(0,4,2)"]
    )
    assert fixed == ["env=wildlife", "alg.hidden=[8,8]"]
    assert swept == {"env.noise": ["0", "3", "6"], "pse": ["none", "da"], "seed": ["0", "2"]}
    with pytest.raises(UsageError, match="option of the sweep itself"):
        sweep.parse(["out=a,b"])
    with pytest.raises(UsageError, match="lists a value twice"):
        sweep.parse(["env.noise=3,3"])
    with pytest.raises(UsageError, match=r"seed lists no value \(seed=range\(0,0\)\)"):
        sweep.parse(["seed=range(0,0)"])
    with pytest.raises(UsageError, match="cells env.noise=0 and env.noise=0.0 are the same config"):
        sweep.make_plan(["env=wildlife", "env.noise=0,0.0"])


def test_cell_names_are_folder_safe():
    assert sweep.cell_name({"env.noise": 3.0, "pse": "da"}) == "env.noise=3.0+pse=da"
    assert sweep.cell_name({"alg.hidden": [8, 8]}) == "alg.hidden=_8__8_"
    assert sweep.cell_name({}) == "single"


def test_env_params_share_a_group_and_static_config_does_not():
    plan = sweep.make_plan(["env=wildlife", "env.noise=0,3,9", "pse=none,da", *TINY])
    assert len(plan.cells) == 6 and len(plan.groups) == 2  # one compiled program per PSE mode
    for members in plan.groups:
        assert len({plan.values[i]["pse"] for i in members}) == 1
        assert sorted(plan.values[i]["env.noise"] for i in members) == [0.0, 3.0, 9.0]
    assert plan.level_key == "env.noise"
    # the symmetry group and the network are static: each value its own program
    plan = sweep.make_plan(
        ["env=wildlife", "env.group=c4,d4", "env.noise=0,6", "alg.hidden=[8],[16]", *TINY]
    )
    assert len(plan.cells) == 8 and len(plan.groups) == 4
    # MPE: the noise mean and variance are params too
    plan = sweep.make_plan(
        ["env=cooperative_navigation", "env.noise=0,2", "env.noise_mean=null,0", *TINY]
    )
    assert len(plan.groups) == 1


def test_bad_cells_are_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "sw"
    assert sweep.main(["env=wildlife", "env.noise=0,12", f"out={out}", *TINY]) == 2
    assert not out.exists()
    with pytest.raises(UsageError, match=r"noise.*\(cell env.noise=12\)"):
        sweep.make_plan(["env=wildlife", "env.noise=0,12", *TINY])


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    """2 noise levels x 2 modes x 2 seeds: two compiled groups of 4 runs."""
    out = tmp_path_factory.mktemp("sweeps") / "sw"
    assert sweep.main(["env=wildlife", "env.noise=0,9", "pse=none,da", f"out={out}", *TINY]) == 0
    return out


def test_sweep_folder(small_sweep):
    out = small_sweep
    for name in ("sweep.yaml", "metrics.csv", "cells.csv", "table.md", "sweep.png", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    record = yaml.safe_load((out / "sweep.yaml").read_text())
    assert record["swept"] == {"env.noise": ["0", "9"], "pse": ["none", "da"]}
    assert len(record["cells"]) == 4 and {c["group"] for c in record["cells"]} == {0, 1}
    for cell in record["cells"]:
        folder = out / "cells" / cell["name"]
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["compiled_runs"] == 4 and summary["seeds"] == 2
        conf = yaml.safe_load((folder / "config.yaml").read_text())
        assert (
            conf["env"]["noise"] == cell["values"]["env.noise"]
            and conf["pse"]["mode"] == cell["values"]["pse"]
        )
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:5] == ["cell", "env.noise", "pse", "seed", "update"]
    assert len(rows) == 4 * 2 * 2  # cells x seeds x updates
    table = (out / "table.md").read_text()
    da_rows = [ln for ln in table.splitlines() if "`da`" in ln]
    assert len(da_rows) == 2 and all(
        "[" in ln.split("|")[7] for ln in da_rows
    )  # a difference to none, with CI
    assert sweep.main([f"out={out}", "env=wildlife", *TINY]) == 2  # the folder holds a sweep


@pytest.mark.slow  # a train run of its own; measured at the default job's size in
# results/reproducibility/cell_vs_train.json (identical with vmap_runs=1)
def test_a_cell_is_the_train_run_of_its_config(small_sweep, tmp_path):
    import jax

    from pse_jax.runs import RunFolder
    from pse_jax.train import main as train

    assert train(["env=wildlife", "env.noise=9", "pse=da", f"out={tmp_path / 'run'}", *TINY]) == 0
    a = RunFolder(tmp_path / "run").read_metrics()
    b = RunFolder(small_sweep / "cells" / "env.noise=9+pse=da").read_metrics()
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["seed"] == y["seed"] and x["update"] == y["update"]
        for k in set(x) - {
            "wall_time_s"
        }:  # a wider vmap may vectorise a reduction differently: float32 rounding only
            np.testing.assert_allclose(float(x[k]), float(y[k]), rtol=1e-4, atol=1e-6, err_msg=k)
    from pse_jax.trained import (
        load_trained,
    )  # and the cell's trained policy loads back as the run's

    for x, y in zip(
        *(
            jax.tree_util.tree_leaves(load_trained(p).states.train.params)
            for p in (tmp_path / "run", small_sweep / "cells" / "env.noise=9+pse=da")
        )
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-5)


def test_a_cell_loads_back_as_its_own_seeds_of_the_group_checkpoint(small_sweep):
    import jax

    from pse_jax.trained import checkpoint_source, load_trained

    cell = small_sweep / "cells" / "env.noise=9+pse=da"
    store, position, count = checkpoint_source(cell)
    assert store == small_sweep / "groups" / "g1" and (position, count) == (
        1,
        2,
    )  # after noise=0 in the da group
    run = load_trained(cell)
    assert run.update == 2 and run.seeds == 2
    noise = np.asarray(run.states.env_params.noise)  # each run's env params travel in its state
    np.testing.assert_array_equal(noise, [9.0, 9.0])
    other = load_trained(small_sweep / "cells" / "env.noise=0+pse=da")
    np.testing.assert_array_equal(np.asarray(other.states.env_params.noise), [0.0, 0.0])
    assert any(
        not np.array_equal(a, b)
        for a, b in zip(
            jax.tree_util.tree_leaves(run.states.train.params),
            jax.tree_util.tree_leaves(other.states.train.params),
        )
    )
    with pytest.raises(UsageError, match="no checkpoint"):
        checkpoint_source(small_sweep / "cells")
    from pse_jax.evaluate import find_evaluation
    from pse_jax.evaluate import main as evaluate  # a cell's name holds "=": still the run folder

    assert evaluate([str(cell), "episodes=2"]) == 0
    record = json.loads(find_evaluation(cell, "greedy-episodes2-seed0").read_text())
    assert record["update"] == 2 and len(record["per_seed"]["episode_return"]) == 2


def test_resume_skips_finished_groups_and_redoes_only_what_was_lost(small_sweep, tmp_path):
    out = tmp_path / "sw"
    shutil.copytree(small_sweep, out)
    record = yaml.safe_load((out / "sweep.yaml").read_text())
    lost = [c["name"] for c in record["cells"] if c["group"] == 1]
    kept = [c["name"] for c in record["cells"] if c["group"] == 0]
    untimed = lambda n: [
        {k: v for k, v in r.items() if k != "wall_time_s"}  # noqa: E731  (the clock differs)
        for r in csv.DictReader(open(out / "cells" / n / "metrics.csv"))
    ]
    before = {n: untimed(n) for n in lost + kept}
    # as if killed during group 1's last chunk: its summaries and last checkpoint never written
    for n in lost:
        (out / "cells" / n / "summary.json").unlink()
    ckpts = out / "groups" / "g1" / "checkpoints"
    shutil.rmtree(ckpts / str(max(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())))
    stamp = {n: (out / "cells" / n / "summary.json").stat().st_mtime_ns for n in kept}
    assert (
        sweep.main([f"resume={out}", "alg.lr=0.1"]) == 2
    )  # only progress / checkpoint_every may change
    assert sweep.main([f"resume={out}"]) == 0
    assert {
        n: (out / "cells" / n / "summary.json").stat().st_mtime_ns for n in kept
    } == stamp  # not retrained
    for n in lost + kept:
        assert untimed(n) == before[n], n
    assert sweep.main([f"resume={tmp_path}"]) == 2  # not a sweep folder


def test_stats_reads_a_sweep_kept_under_results(small_sweep, tmp_path):
    """A kept sweep (results/sweeps/run.sh keeps sweep.yaml, the tidy metrics gzipped and each
    cell's config and summary) gives the same statistics as the sweep folder it was kept from."""
    import gzip

    from pse_jax import stats

    kept = tmp_path / "kept"
    kept.mkdir()
    shutil.copy(small_sweep / "sweep.yaml", kept)
    (kept / "metrics.csv.gz").write_bytes(gzip.compress((small_sweep / "metrics.csv").read_bytes()))
    for cell in (small_sweep / "cells").iterdir():
        (kept / "cells" / cell.name).mkdir(parents=True)
        for name in ("config.yaml", "summary.json"):
            shutil.copy(cell / name, kept / "cells" / cell.name)
    assert stats.main([str(small_sweep), "--out", str(tmp_path / "a")]) == 0
    assert stats.main([str(kept), "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "cells.csv").read_text() == (tmp_path / "b" / "cells.csv").read_text()
    assert (tmp_path / "a" / "table.md").read_text() == (tmp_path / "b" / "table.md").read_text()


def test_compare_takes_sweep_folders(small_sweep, tmp_path, capsys):
    from pse_jax.compare import main as compare

    assert compare([str(small_sweep), "--out", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    finals, curves = out.split("differences to ")
    assert finals.count("sw/env.noise=") == 4 and "random policy" in finals
    # the return curves against the first cell: area, steps to threshold, equal time and final,
    # each with its difference
    assert (
        curves.count("sw/env.noise=") == 1 + 4
        and "equal time" in curves
        and "mean return over training" in curves
    )
    lines = [ln for ln in curves.splitlines()[1:] if ln.startswith("sw/env.noise=")]
    assert all(ln.count("[") == (4 if i == 0 else 8) for i, ln in enumerate(lines)), lines
    assert compare([str(small_sweep), "--out", str(tmp_path / "c.png"), "--baseline", "nope"]) == 2


@pytest.mark.slow
def test_sweep_shards_runs_over_devices(tmp_path):
    import os
    import subprocess
    import sys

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
            "pse_jax.sweep",
            "env=wildlife",
            "env.noise=0,9",
            f"out={tmp_path / 'sw'}",
            *TINY,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert "4 runs (2 cells x 2 seeds) sharded over 2 devices" in proc.stdout
    assert (tmp_path / "sw" / "table.md").exists()
    # the same sweep on one device gives the same numbers
    assert sweep.main(["env=wildlife", "env.noise=0,9", f"out={tmp_path / 'one'}", *TINY]) == 0
    from pse_jax.runs import RunFolder

    for cell in ("env.noise=0", "env.noise=9"):
        a = RunFolder(tmp_path / "sw" / "cells" / cell).read_metrics()
        b = RunFolder(tmp_path / "one" / "cells" / cell).read_metrics()
        assert len(a) == len(b) == 4
        for x, y in zip(a, b):
            for k in set(x) - {"wall_time_s"}:  # (the clock differs)
                np.testing.assert_allclose(
                    float(x[k]), float(y[k]), rtol=1e-4, atol=1e-6, err_msg=k
                )


def _fake_run(path, env, metrics):
    """A finished run folder of ``env`` logging ``metrics`` for 2 seeds and 3 updates."""
    from pse_jax.runs import RunFolder, final_stats

    path.mkdir(parents=True)
    rows = [
        {"seed": s, "update": u, "env_steps": 10 * u, **{k: float(s + u) for k in metrics}}
        for u in (1, 2, 3)
        for s in (0, 1)
    ]
    RunFolder(path).append_metrics(rows)
    summary = {
        "env": env,
        "seeds": 2,
        "final": {k: final_stats(rows, k) for k in metrics},
        "random_policy": {k: 0.0 for k in metrics},
        "env_steps_per_s": 1.0,
    }
    (path / "summary.json").write_text(json.dumps(summary))


def test_compare_mixes_envs_with_different_metrics(tmp_path, capsys):
    from pse_jax.compare import main as compare

    _fake_run(tmp_path / "w", "wildlife", ["episode_return", "capture"])
    _fake_run(tmp_path / "n", "cooperative_navigation", ["episode_return", "landmarks_covered"])
    assert (
        compare([str(tmp_path / "w"), str(tmp_path / "n"), "--out", str(tmp_path / "c.png")]) == 0
    )
    out, err = capsys.readouterr()
    header, w, n = out.splitlines()[:3]
    assert "capture" in header and "landmarks_covered" in header
    assert "—" in w and "—" in n  # each lacks the other's task metric
    assert "3.500 [no interval below 3 seeds]" in w  # seeds end at 3 and 4: too few for one
    assert "runs of 2 envs" in out and (tmp_path / "c.png").exists()
    assert "warning: the runs differ in env (cooperative_navigation, wildlife)" in err


def test_help_lists_every_option_with_its_meaning(capsys):
    from pse_jax.options_help import missing_meanings
    from pse_jax.train import main as train

    assert sweep.main(["--help"]) == 0 and "python -m pse_jax.sweep" in capsys.readouterr().out
    assert train(["-h", "env=cooperative_navigation", "alg=maddpg"]) == 0
    text = capsys.readouterr().out
    assert "python -m pse_jax.train" in text and "dist.num_processes=N" in text
    # values as composed for the env and algorithm asked for, each beside its meaning
    assert "alg.actor_lr=0.001" in text and "actor's Adam learning rate" in text
    assert "env.n_landmarks=3" in text and "landmarks to cover" in text
    for env in ("wildlife", "cooperative_navigation", "predator_prey", "formation", "jaxmarl"):
        for alg in ("mappo", "qmix", "maddpg"):
            conf = compose([f"env={env}", f"alg={alg}"])
            assert missing_meanings(conf) == [], (env, alg)
    # the other key=value commands, and the --flags ones say why they differ
    from pse_jax import evaluate, quantify

    assert evaluate.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "episodes=1000  fresh episodes per seed" in text and "Argument styles" in text
    assert quantify.main(["--help", "env=formation"]) == 0
    text = capsys.readouterr().out
    assert "permutations=200  permutation-test resamples" in text
    assert "env.noise=0.0" in text and "peak terrain height in centimetres" in text
    from pse_jax import compare

    with pytest.raises(SystemExit):
        compare.main(["--help"])
    assert "Argument styles" in capsys.readouterr().out


def test_help_starts_no_jax_backend():
    code = (
        "import contextlib, io; from pse_jax.train import main\n"
        "with contextlib.redirect_stdout(io.StringIO()): main(['--help'])\n"
        "import jax._src.xla_bridge as xb; print('backends', len(xb._backends))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "backends 0" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.slow  # ~1 s per sweep: every cell of every sweep is composed and built
def test_every_sweep_of_run_sh_builds():
    """``results/sweeps/run.sh``'s sweep definitions are valid sweeps: a typo in one would
    otherwise surface only when its turn comes, hours into a run of the script."""
    import re
    import shlex

    text = (Path(__file__).resolve().parents[1] / "results" / "sweeps" / "run.sh").read_text()
    specs = dict(re.findall(r'^\s*\[([\w.-]+)\]="([^"]*)"', text, re.M))
    assert len(specs) > 40 and "figure3-d4-eq" in specs
    for name, spec in specs.items():
        plan = sweep.make_plan([*shlex.split(spec), "seeds=8"])
        assert plan.cells, name
