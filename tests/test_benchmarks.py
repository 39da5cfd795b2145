"""The benchmark scripts run (``--quick``), print their table and write JSON with the expected keys.

Several scripts named at once run in parallel subprocesses (each is mostly
single-threaded XLA compilation).
"""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import benchmark_envs  # noqa: E402


def _run_quick(tmp_path, names, extra=(), timeout=300):
    # output goes to files, not pipes: a child that fills a pipe no one reads yet would block
    procs = {}
    for name in names:
        out, log = tmp_path / f"{name}.json", tmp_path / f"{name}.log"
        with open(log.with_suffix(".out"), "w") as stdout, open(log, "w") as stderr:
            procs[name] = (
                out,
                log,
                subprocess.Popen(
                    [
                        sys.executable,
                        str(ROOT / "benchmarks" / f"{name}.py"),
                        "--quick",
                        "--out",
                        str(out),
                        *extra,
                    ],
                    stdout=stdout,
                    stderr=stderr,
                    text=True,
                    cwd=ROOT,
                ),
            )
    done = {}
    try:
        for name, (out, log, proc) in procs.items():
            proc.wait(timeout=timeout)
            assert proc.returncode == 0, f"{name} failed:\n{log.read_text()[-4000:]}"
            assert out.exists(), f"{name} wrote no JSON"
            done[name] = (log.with_suffix(".out").read_text(), json.loads(out.read_text()))
    finally:  # none may outlive a failed or timed-out test
        for _, _, proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return done


def _check_machine(stdout, data):
    assert "machine:" in stdout and "cpu_count=" in stdout
    assert data["machine"]["devices"] and data["machine"]["cpu_count"] >= 1
    assert data["quick"] is True


def _check_env_throughput(stdout, data):
    _check_machine(stdout, data)
    assert "env steps/s" in stdout and "compile s" in stdout
    assert data["benchmark"] == "env_throughput"
    seen = {(r["env"], r["num_envs"]) for r in data["results"]}
    assert seen == {(e, n) for e in data["config"]["envs"] for n in data["config"]["sizes"]}
    assert set(data["config"]["envs"]) == set(benchmark_envs()) - (
        {"jaxmarl"} if "--no-jaxmarl" in stdout else set()
    )
    for r in data["results"]:
        assert (
            r["steps_per_s"] > 0
            and r["compile_s"] > 0
            and len(r["call_s"]) == data["config"]["repeats"]
        )
        assert (
            r["raw_step"]["steps_per_s"] > 0
            and len(r["raw_step"]["call_s"]) == data["config"]["repeats"]
        )
        assert r["auto_reset_cost"] == pytest.approx(
            r["raw_step"]["steps_per_s"] / r["steps_per_s"] - 1
        )
        assert f"{r['env']}" in stdout
    assert "reset cost" in stdout


# ~25 s of compiling three envs; the other benchmark scripts' quick runs are slow too
@pytest.mark.slow
def test_benchmark_scripts_quick(tmp_path):
    stdout, data = _run_quick(tmp_path, ["env_throughput"], ["--no-jaxmarl"])["env_throughput"]
    _check_env_throughput(stdout, data)
    assert data["jaxmarl"]["available"] is False
    if importlib.util.find_spec("jaxmarl") is None:
        assert "jaxmarl is not installed" in stdout and 'pip install -e ".[bench]"' in stdout
    else:
        assert "JaxMARL comparison skipped (--no-jaxmarl)" in stdout


@pytest.mark.slow  # JaxMARL's two MPE envs take minutes to compile
def test_env_throughput_against_jaxmarl(tmp_path):
    pytest.importorskip("jaxmarl")
    stdout, data = _run_quick(tmp_path, ["env_throughput"])["env_throughput"]
    _check_env_throughput(stdout, data)
    assert data["jaxmarl"]["available"] is True and "dynamics differ" in stdout
    assert {p["num_envs"] for p in data["jaxmarl"]["pairs"]} == set(data["config"]["sizes"])
    assert all(
        p["ratio_ours_over_theirs"] > 0 and p["ratio_ours_noise1_over_theirs"] > 0
        for p in data["jaxmarl"]["pairs"]
    )


# the sweep CLI and tests/test_sweep.py cover vmapped seeds and levels in the default suite
@pytest.mark.slow
def test_sweep_scaling_quick(tmp_path):
    runs = _run_quick(tmp_path, ["sweep_scaling"])
    stdout, data = runs["sweep_scaling"]
    _check_machine(stdout, data)
    assert "seq/vmap" in stdout and "vmap compile s" in stdout
    assert data["benchmark"] == "sweep_scaling"
    axes = {r["axis"] for r in data["results"]}
    assert axes == {"seeds", "noise"}
    for r in data["results"]:
        for k in (
            "n",
            "vmap_s",
            "sequential_s",
            "vmap_per_item_s",
            "sequential_per_item_s",
            "speedup_sequential_over_vmap",
            "compile_s",
        ):
            assert k in r, k
        assert r["vmap_s"] > 0 and r["sequential_s"] > 0
    assert data["compile_s"]["single"] > 0
    assert all(r["last_seed_agrees"] for r in data["results"] if r["axis"] == "seeds")
    checks = data["checks"]
    assert any(k.endswith("differs_from_level9") and v for k, v in checks.items())
    assert all(v for k, v in checks.items() if k.endswith("equals_concrete_seed_run"))


@pytest.mark.slow  # every benchmark script's quick run is behind slow (minutes of compiling in all)
def test_train_throughput_quick(tmp_path):
    stdout, data = _run_quick(tmp_path, ["train_throughput"])["train_throughput"]
    _check_machine(stdout, data)
    assert (
        "env steps/s" in stdout
        and "ratio to none" in stdout
        and "pse/none" in stdout
        and "of matmul" in stdout
    )
    assert data["benchmark"] == "train_throughput"
    cfg = data["config"]
    assert {(r["env"], r["mode"]) for r in data["training"]} == {
        (e, m) for e in cfg["envs"] for m in cfg["modes"]
    }
    for r in data["training"]:
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and r["update_s"] > 0
        assert r["ratio_to_none"] > 0 and (r["mode"] != "none" or r["ratio_to_none"] == 1.0)
    assert [r["group"] for r in data["group_scaling"]] == cfg["groups"]
    for r in data["group_scaling"]:
        assert r["none_num_envs"] == r["pse_num_envs"] * r["group_size"]
        for k in (
            "pse_update_s",
            "none_update_s",
            "ratio_pse_over_none",
            "pse_s_per_env_step",
            "none_s_per_env_step",
        ):
            assert r[k] > 0, k
    assert data["matmul"]["flops_per_s"] > 0
    for r in data["flops"]:
        assert r["flops_cost_analysis"] > 0 and r["flops_per_s"] > 0 and r["fraction_of_matmul"] > 0
    assert all(len(r["update_call_s"]) == cfg["repeats"] for r in data["results"])


@pytest.mark.slow
def test_mjx_throughput_quick(tmp_path):
    pytest.importorskip("mujoco.mjx")
    stdout, data = _run_quick(tmp_path, ["mjx_throughput"])["mjx_throughput"]
    _check_machine(stdout, data)
    assert "MJX/C" in stdout and "control steps/s" in stdout
    assert data["benchmark"] == "mjx_throughput"
    cfg = data["config"]
    assert {(r["impl"], r["num_envs"]) for r in data["results"]} == {
        (k, n) for k in cfg["kinds"] for n in cfg["sizes"]
    }
    for r in data["results"]:
        assert (
            r["steps_per_s"] > 0
            and r["c_steps_per_s_interleaved"] > 0
            and r["ratio_mjx_over_c"] > 0
        )
        assert len(r["call_s"]) == cfg["repeats"] and r["compile_s"] > 0
        assert r["memory"]["bytes_per_env"] > 0 and r["memory"]["argument_bytes"] > 0
    assert data["c_mujoco"]["steps_per_s"] > 0 and data["mode"] == "quick"


@pytest.mark.slow
def test_alg_throughput_quick(tmp_path):
    stdout, data = _run_quick(tmp_path, ["alg_throughput"])["alg_throughput"]
    _check_machine(stdout, data)
    assert "grad steps/s" in stdout and data["benchmark"] == "alg_throughput"
    assert {r["alg"] for r in data["results"]} == {"mappo", "mappo-gru", "qmix", "maddpg"}
    for r in data["results"]:
        assert r["steps_per_s"] > 0 and r["grad_steps_per_update"] >= 1 and r["compile_s"] > 0
        assert len(r["update_call_s"]) == data["config"]["repeats"]


@pytest.mark.slow
def test_network_throughput_quick(tmp_path):
    out = tmp_path / "network_throughput.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "alg_throughput.py"),
            "--networks",
            "--quick",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    data = json.loads(out.read_text())
    _check_machine(proc.stdout, data)
    assert data["benchmark"] == "network_throughput"
    assert {(r["env"], r["alg"]) for r in data["results"]} == {
        ("wildlife-egocentric", "mappo-mpn"),
        ("wildlife-egocentric", "mappo-eqmpn"),
    }
    assert all(r["steps_per_s"] > 0 for r in data["results"])


@pytest.mark.slow
def test_sweep_cli_benchmark_quick(tmp_path):
    out = tmp_path / "sweep_cli.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "sweep_scaling.py"),
            "--cli",
            "--quick",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    data = json.loads(out.read_text())
    _check_machine(proc.stdout, data)
    assert data["benchmark"] == "sweep_cli"
    g, s = data["parts"]["group"], data["parts"]["sequential"]
    assert g["runs"] == s["runs"] == 4  # 2 levels x 2 seeds, the same runs on both sides
    for part in (g, s):
        assert (
            part["wall_s"] >= part["compile_s"] + part["train_s"] > 0 and part["peak_rss_mib"] > 0
        )
    assert s["compile_s"] > g["compile_s"]  # four compiles against one


@pytest.mark.slow
def test_profile_update_quick(tmp_path):
    """The profile attributes the update's time to its named parts, and the parts add up."""
    stdout, data = _run_quick(tmp_path, ["profile_update"])["profile_update"]
    _check_machine(stdout, data)
    assert data["benchmark"] == "profile_update" and "busy ms / update" in stdout
    for r in data["results"].values():
        parts = r["parts"]
        assert {
            "rollout",
            "gae",
            "optimizer",
            "loss: actor forward",
            "loss: actor backward",
            "loss: critic forward",
            "loss: critic backward",
        } <= set(parts)
        assert sum(p["share"] for p in parts.values()) == pytest.approx(1.0)
        assert sum(p["busy_ms"] for p in parts.values()) == pytest.approx(r["busy_ms_per_update"])
        assert r["wall_ms_per_update"] > 0 and r["top_ops"]
        named = sum(p["share"] for k, p in parts.items() if not k.startswith("other"))
        assert named > 0.5, parts  # most of the time is attributed to a named part


def test_profile_parts_from_scope_names():
    from profile_update import part

    prefix = "jit(<lambda>)/vmap()/while/body/closed_call/"
    assert part(prefix + "rollout/while/body/closed_call/Actor/Torso_0/dot_general") == "rollout"
    assert (
        part(prefix + "while/body/closed_call/loss/jvp(Actor)/Torso_0/mul") == "loss: actor forward"
    )
    assert (
        part(prefix + "while/body/closed_call/loss/transpose(jvp(Critic))/select_n")
        == "loss: critic backward"
    )
    assert part(prefix + "while/body/loss/jvp(RecurrentQ)/dot_general") == "loss: agent Q forward"
    assert (
        part(prefix + "while/body/loss/transpose(jvp(ActionCritic))/add")
        == "loss: Q critic backward"
    )
    assert part(prefix + "while/body/cond/branch_1_fun/while/body/sample/gather") == "sample"
    assert (
        part(prefix + "while/body/closed_call/jvp(loss)/jvp(jit(log_softmax))/exp")
        == "loss: augment, ratio, consistency forward"
    )
    assert part(prefix + "while/body/closed_call/optimizer/add") == "optimizer"
    assert part(prefix + "add").startswith("other")


@pytest.mark.slow
def test_vmap_block_quick(tmp_path):
    stdout, data = _run_quick(tmp_path, ["vmap_block"])["vmap_block"]
    _check_machine(stdout, data)
    assert data["benchmark"] == "vmap_block" and "one at a time" in stdout
    for r in data["results"]:
        assert (
            r["vmapped_ms_per_update"] > 0
            and r["one_at_a_time_ms_per_update"] > 0
            and r["rows"] > 0
        )
        assert r["speedup_one_at_a_time"] == pytest.approx(
            r["vmapped_ms_per_update"] / r["one_at_a_time_ms_per_update"]
        )
        assert r["default_block"] == (1 if r["rows"] >= data["sequential_rows"] else r["runs"])
        assert all(len(v) == data["repeats"] for v in r["update_s"].values())


# ~45 s: one MJX compile, then 4 episodes of 150 steps on flat and on rough ground
@pytest.mark.slow
def test_formation_scripted_quick(tmp_path):
    pytest.importorskip("mujoco.mjx")
    stdout, data = _run_quick(tmp_path, ["formation_scripted"])["formation_scripted"]
    _check_machine(stdout, data)
    assert data["benchmark"] == "formation_scripted" and "Straight-line lower bound" in stdout
    cfg = data["config"]
    assert cfg["controller"]["stop_radius"] < cfg["env_goal_tolerance"]
    flat = data["terrains"]["flat"]
    assert len(data["terrains"]) == 2 and {t["noise"] for t in data["terrains"].values()} == {
        0.0,
        cfg["noise"],
    }
    for t in data["terrains"].values():
        assert {(r["horizon"], r["tolerance"]) for r in t["results"]} == {
            (h, tol) for h in cfg["horizons"] for tol in cfg["tolerances"]
        }
        for r in t["results"]:
            assert (
                0 <= r["formation_rate"] <= r["robots_within"] <= 1
                and r["formation_rate"] <= r["ever_formed"]
            )
            assert 0 <= r["risky_rate"] <= 1 and r["final_distance"] >= 0
        last = [r for r in t["results"] if r["horizon"] == max(cfg["horizons"])]
        ep = t["episodes"]
        assert all(
            r["final_distance"] == pytest.approx(np.mean(ep["final_distance"]), abs=1e-3)
            for r in last
        )
        assert t["results"][0]["initial_distance"] == pytest.approx(
            np.mean(ep["initial_distance"]), abs=1e-3
        )
        # no episode forms sooner than its farthest robot can drive there at top speed
        v = cfg["top_speed_m_per_step"]
        for d0, first in zip(ep["initial_distance"], ep["first_formed_step"]):
            assert first is None or first >= (max(d0) - cfg["env_goal_tolerance"]) / v - 1
    # right wheel faster turns the robot counter-clockwise, as the controller assumes
    assert flat["sign_check_right_faster_turns_ccw"]["agree_first_10_steps"] > 0.95
    # on flat ground every robot of every episode ends closer to its goal than it started
    assert flat["robots_closer_than_start"] == 1.0
    d0, d1 = (
        np.asarray(flat["episodes"]["initial_distance"]),
        np.asarray(flat["episodes"]["final_distance"]),
    )
    assert d0.shape == (cfg["num_envs"], 4) and np.all(d1 < d0) and d1.mean() < 0.5 * d0.mean()


@pytest.mark.slow  # eight MJX compiles of tiny batches
def test_mjx_profile_quick(tmp_path):
    pytest.importorskip("mujoco.mjx")
    # eight MJX programs to compile, slower still beside another slow test on two cores
    stdout, data = _run_quick(tmp_path, ["mjx_profile"], timeout=900)["mjx_profile"]
    _check_machine(stdout, data)
    assert data["benchmark"] == "mjx_profile" and "mjx.step cut short" in stdout
    stages = data["stages"]
    assert [s["stage"] for s in stages][-1] == "+ integration (step)"
    assert all(s["ms_per_control_step_per_env"] > 0 for s in stages)
    assert sum(s["part_ms"] for s in stages) == pytest.approx(
        stages[-1]["ms_per_control_step_per_env"]
    )
    cfg = data["config"]
    assert [r["variant"] for r in data["results"]] == cfg["variants"]
    for r in data["results"]:
        assert (
            r["steps_per_s"] > 0 and r["c_steps_per_s"] > 0 and len(r["call_s"]) == cfg["repeats"]
        )
        assert r["checks"]["finite"] and 0.5 < r["checks"]["flat_straight_fraction_of_ideal"] < 1.05
    assert data["results"][0]["speedup_over_default"] == 1.0


@pytest.mark.slow
def test_processes_benchmark_quick(tmp_path):
    """The same sweep trained 1 process x 2 cores, 1 x 2 devices, 2 processes x 1 core and 1 x 1
    core: every way's timings stored, the sweep each trained finished."""
    stdout, data = _run_quick(tmp_path, ["processes"], timeout=900)["processes"]
    assert data["machine"]["cpu_count"] >= 1 and "train time vs 1 process" in stdout
    assert set(data["median"]) == {
        "1 process, 1 device",
        "1 process, 2 devices",
        "2 processes x 1 device",
        "1 process, 1 device, 1 core",
    }
    for way in data["median"].values():
        assert way["wall_s"] >= way["compile_s"] + way["train_s"] > 0 and way["env_steps_per_s"] > 0


def test_the_copy_yardstick_traces_images_that_are_the_real_sample():
    """``alg_throughput``'s ``copy`` mode times one extra pass and nothing else: while it is on,
    every image ``pse.augment_each`` makes is the real sample (the roles' ``KEEP`` fields left
    as they are), and the real augmentation is back afterwards."""
    import jax.numpy as jnp
    from alg_throughput import copies_for_images

    from envs.core import make
    from pse_jax import pse as P
    from train.mappo import PPO_ROLES, PPOBatch

    group = make("wildlife").group
    real = P.augment_each
    x = jnp.arange(2 * 3 * 4 * 5, dtype=jnp.float32).reshape(2, 3, 4, 5)
    fields = {name: jnp.zeros((2, 3)) for name in PPOBatch._fields}
    batch = PPOBatch(**{**fields, "obs": x})
    element = jnp.ones((2, 2, 3), jnp.int32)
    with copies_for_images(True):
        images = P.augment_each(group, batch, PPO_ROLES, element)
    assert P.augment_each is real
    keep = [n for n in PPOBatch._fields if PPO_ROLES.get(n) == P.KEEP]
    for name in PPOBatch._fields:
        got, want = getattr(images, name), getattr(batch, name)
        if name in keep:
            assert got is want
        else:
            np.testing.assert_array_equal(got, jnp.broadcast_to(want, (2,) + want.shape))
