"""After training: ``python -m pse_jax.evaluate`` (every seed's trained policy on fresh episodes,
each env counted for its first episode, under the run's env or other env parameters) and
``python -m pse_jax.render`` (a GIF or an MP4, two runs side by side, a strip of frames); bad input
is one line."""

import json
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.core import AutoReset
from envs.mpe import make_cooperative_navigation, make_params
from pse_jax.evaluate import episode_program, find_evaluation
from pse_jax.evaluate import main as evaluate
from pse_jax.train import main as train

TINY = [
    "seeds=2",
    "total_steps=200",
    "alg.num_envs=4",
    "alg.rollout_len=25",
    "alg.update_epochs=1",
    "progress=false",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    assert train(["env=wildlife", "pse=none", "logger=tensorboard", f"out={out}", *TINY]) == 0
    return out


def test_each_env_counts_its_first_episode_with_the_env_own_return():
    """A constant policy on cooperative navigation (no early termination, deterministic at noise
    0): every episode lasts the time limit, and its return is the mean over agents of the rewards
    summed from the env's own reset, replayed here step by step."""
    env, params, E = make_cooperative_navigation(), make_params(0.0), 5
    action = jnp.full((env.n_agents,), 2, jnp.int32)
    learner = types.SimpleNamespace(
        greedy=lambda state: (jnp.zeros(()), lambda c, obs: (c, action))
    )
    key = jax.random.PRNGKey(4)
    out = jax.jit(episode_program(learner, env, params, E, greedy=True))(None, key)
    assert bool(out["finished"].all())
    np.testing.assert_array_equal(out["episode_length"], np.full(E, env.max_steps))
    wrapped = AutoReset(env)
    _, state = jax.jit(jax.vmap(wrapped.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.split(key)[0], E), params
    )
    state, total = state.env_state, np.zeros(E)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))  # compiled once for every step
    for t in range(env.max_steps):
        _, state, reward, *_ = step(
            jax.random.split(jax.random.PRNGKey(t), E),
            state,
            jnp.broadcast_to(action, (E, env.n_agents)),
            params,
        )
        total += np.asarray(reward).mean(axis=1)
    np.testing.assert_allclose(out["episode_return"], total, rtol=1e-5, atol=1e-4)


def test_evaluate_writes_per_seed_metrics_with_intervals(run, capsys, monkeypatch):
    from envs.wildlife import WildlifeMonitoring

    # a metric counted per step is also given per step of the episode (formation's risky states)
    monkeypatch.setattr(WildlifeMonitoring, "rate_metrics", ("capture",))
    assert evaluate([str(run), "episodes=16"]) == 0
    record = json.loads(find_evaluation(run, "greedy-episodes16-seed0").read_text())
    assert (
        record["seeds"] == 2 and record["episodes_per_seed"] == 16 and record["policy"] == "greedy"
    )
    for key in ("episode_return", "episode_length", "capture"):
        per_seed, over = record["per_seed"][key], record["over_seeds"][key]
        assert len(per_seed) == 2
        assert over["mean"] == pytest.approx(np.mean(per_seed), rel=1e-6)
        assert np.isnan(over["ci95"]).all()  # 2 seeds: no interval (said on the output)
    assert record["over_seeds"]["capture"]["range"] == [0, 1]
    assert record["over_seeds"]["episode_length"]["range"] == [1, 100]
    assert "episode_return" not in [k for k, v in record["over_seeds"].items() if "range" in v]
    assert all(0 <= c <= 1 for c in record["per_seed"]["capture"])
    assert all(1 <= n <= 100 for n in record["per_seed"]["episode_length"])
    for rate, capture in zip(record["per_seed"]["capture_rate"], record["per_seed"]["capture"]):
        assert 0 <= rate <= capture and (rate > 0) == (
            capture > 0
        )  # one capture step per episode of >= 1 steps
    update = record["update"]  # the file is named by the checkpoint's update
    printed = capsys.readouterr().out
    assert f"greedy-episodes16-seed0-update{update}.json" in printed
    assert "[no interval below 3 seeds]" in printed and "2 seeds: no interval" in printed
    assert evaluate([str(run), "episodes=16"]) == 0  # the same call, the same numbers
    assert (
        json.loads(find_evaluation(run, "greedy-episodes16-seed0").read_text())["per_seed"]
        == record["per_seed"]
    )


def test_an_evaluation_of_a_later_checkpoint_keeps_the_earlier_one(tmp_path):
    """Files carry the checkpoint's update: a run evaluated, trained further and evaluated again
    keeps both; the name without the update finds the latest, and files named before updates
    were part of the name are still found."""
    folder = tmp_path / "eval"
    folder.mkdir()
    assert find_evaluation(tmp_path, "greedy-episodes16-seed0") is None
    for update in (40, 125, 9):
        (folder / f"greedy-episodes16-seed0-update{update}.json").write_text("{}")
    (folder / "greedy-env.noise=9-episodes16-seed0-update200.json").write_text("{}")  # another
    assert find_evaluation(tmp_path, "greedy-episodes16-seed0").name.endswith("-update125.json")
    exact = find_evaluation(tmp_path, "greedy-episodes16-seed0-update40")
    assert exact.name == "greedy-episodes16-seed0-update40.json"
    (folder / "greedy-episodes16-seed0.json").write_text("{}")  # an evaluation stored earlier
    old = find_evaluation(tmp_path, "greedy-episodes16-seed0")
    assert old.name == "greedy-episodes16-seed0.json"


@pytest.mark.slow  # another compile of the evaluation; the default run checks the greedy one
def test_evaluate_under_other_env_params_and_exploring(run):
    assert evaluate([str(run), "episodes=16", "greedy=false", "env.noise=9"]) == 0
    record = json.loads(find_evaluation(run, "explore-env.noise=9-episodes16-seed0").read_text())
    assert record["env_overrides"] == ["env.noise=9"] and record["policy"] == "explore"
    if find_evaluation(run, "greedy-episodes16-seed0") is None:  # written by the test above
        assert evaluate([str(run), "episodes=16"]) == 0
    greedy = json.loads(find_evaluation(run, "greedy-episodes16-seed0").read_text())
    assert record["per_seed"]["episode_return"] != greedy["per_seed"]["episode_return"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["episodes=0"], "episodes must be >= 1"),
        (["greedy=maybe"], "greedy must be true or false"),
        (["alg.lr=1"], "unknown option 'alg.lr'"),
        (["episodes"], "is not key=value"),
        (["env.size=5"], "changes the env's obs_dim"),
        (["env.noise=99"], "noise"),
        (["episodes=100000000"], "episodes per seed fit at once (lower episodes=)"),
    ],
)
def test_bad_input_is_one_line(run, args, message, capsys):
    assert evaluate([str(run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_a_folder_without_a_checkpoint_is_one_line(run, tmp_path, capsys):
    (tmp_path / "config.yaml").write_text((run / "config.yaml").read_text())
    assert evaluate([str(tmp_path)]) == 2
    assert evaluate([str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 2 and "has no checkpoint yet" in err[0] and "is not a run folder" in err[1]
    ), err
    assert not (tmp_path / "eval").exists()


@pytest.mark.slow  # three more learners to compile; MAPPO's discrete policy is evaluated above
@pytest.mark.parametrize(
    "overrides",
    [
        ["env=wildlife", "alg=qmix"],
        ["env=cooperative_navigation", "env.actions=continuous", "alg=maddpg"],
        ["env=cooperative_navigation", "env.actions=continuous"],
    ],
)
def test_every_learner_has_a_greedy_and_an_exploring_policy(overrides):
    """QMIX (epsilon), MADDPG's Gaussian exploration and MAPPO's Gaussian policy: both policies
    finish every episode, and exploring differs from greedy."""
    from pse_jax.experiment import build, compose

    exp = build(compose(overrides))
    learner = exp.learner()
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    out = {
        g: jax.jit(episode_program(learner, exp.env, exp.env_params, 8, g))(
            state, jax.random.PRNGKey(1)
        )
        for g in (True, False)
    }
    for g in out.values():
        assert bool(g["finished"].all()) and np.isfinite(np.asarray(g["episode_return"])).all()
    assert not np.allclose(out[True]["episode_return"], out[False]["episode_return"])


# ----------------------------------------------------------------------------------------------
# render
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["wildlife", "cooperative_navigation", "predator_prey"])
def test_every_drawn_task_draws_its_state(task, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs import core
    from pse_jax.drawing import draw_state

    env = core.make(task)
    _, state = env.reset(jax.random.PRNGKey(0), env.default_params())
    fig, ax = plt.subplots()
    draw_state(ax, task, env, jax.tree_util.tree_map(np.asarray, state))
    assert len(ax.patches) >= env.n_agents  # a disc per agent, at least
    fig.savefig(tmp_path / "state.png")
    plt.close(fig)


def test_render_draws_a_gif_of_the_whole_episode_and_a_strip(run, tmp_path, capsys):
    from PIL import Image

    from pse_jax.render import main as render

    assert render([str(run), "--out", str(tmp_path / "ep.gif")]) == 0
    steps = int(capsys.readouterr().out.split(" steps,")[0].rsplit(" ", 1)[-1])
    with Image.open(tmp_path / "ep.gif") as gif:
        assert gif.n_frames == steps + 1  # the start, then every step to the episode's end
    assert render([str(run), "--frames", "4", "--out", str(tmp_path / "strip.png")]) == 0
    with Image.open(tmp_path / "strip.png") as strip:
        assert strip.width > 3 * strip.height  # four frames in a row
    before = (tmp_path / "strip.png").read_bytes()
    capsys.readouterr()
    assert render([str(run), "--frames", "2", "--out", str(tmp_path / "strip.png")]) == 2
    assert "exists: pass --overwrite" in capsys.readouterr().err
    assert (tmp_path / "strip.png").read_bytes() == before
    assert (
        render([str(run), "--frames", "2", "--out", str(tmp_path / "strip.png"), "--overwrite"])
        == 0
    )


@pytest.mark.slow  # a third episode and its frames; the default run draws the GIF and the strip
def test_render_writes_an_mp4_of_the_whole_episode(run, tmp_path, capsys):
    import imageio_ffmpeg  # the dev extra holds the video extra

    from pse_jax.render import main as render

    assert render([str(run), "--out", str(tmp_path / "ep.mp4")]) == 0
    steps = int(capsys.readouterr().out.split(" steps,")[0].rsplit(" ", 1)[-1])
    assert (tmp_path / "ep.mp4").read_bytes()[4:8] == b"ftyp"  # an MP4 container
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "ep.mp4"))[0] == steps + 1


@pytest.mark.slow  # three more episode compiles; the default run draws one run
def test_compare_draws_two_runs_on_the_same_seeded_episode(run, tmp_path, capsys):
    """The run beside itself: the same start and policy give the same episode in both panels;
    another episode seed starts elsewhere."""
    import shutil

    import yaml

    from pse_jax.drawing import episode, first_frame_equal
    from pse_jax.render import main as render
    from pse_jax.trained import load_trained

    assert (
        render(
            [str(run), "--compare", str(run), "--seed-index", "1", "--out", str(tmp_path / "c.gif")]
        )
        == 0
    )
    left, right = [ln for ln in capsys.readouterr().out.splitlines() if "update " in ln]
    assert left == right
    trained = load_trained(run)
    carry, act = trained.learner.greedy(trained.seed_state(1))
    env, params = trained.exp.env, trained.exp.env_params
    starts = [episode(env, params, act, carry, jax.random.PRNGKey(s)) for s in (0, 4)]
    assert not first_frame_equal(*starts)
    other = tmp_path / "other"
    shutil.copytree(run, other)
    conf = yaml.safe_load((other / "config.yaml").read_text())
    conf["env"]["noise"] = 3
    (other / "config.yaml").write_text(yaml.safe_dump(conf))
    assert render([str(run), "--compare", str(other)]) == 2
    assert "needs a run of the same env config" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "0"], "--frames must be >= 1"),
        (["--seed-index", "5"], "seed index must be in [0, 2)"),
        (["--out", "/nonexistent/x.gif"], "is not a folder"),
        (["--out", "episode.avi"], "a movie is .gif or .mp4"),
        (["--frames", "4", "--out", "strip.mp4"], "a strip of frames is one of .png"),
        (["--out", "episode.html"], "an .html page (brax's 3-D viewer) draws one formation run"),
    ],
)
def test_render_bad_input_is_one_line(run, args, message, capsys):
    from pse_jax.render import main as render

    assert render([str(run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------


def _check_exported_equals_greedy(trained, state, folder, steps=3, batch=5):
    """The jax.export artifact and the numpy forward pass act as ``learner.greedy`` does, on a
    batch of observations, over a few steps (a recurrent state carried through)."""
    import importlib.util

    from jax import export

    spec = json.loads((folder / "policy.json").read_text())
    policy = export.deserialize(bytearray((folder / "policy.jax").read_bytes()))
    module = importlib.util.spec_from_file_location("forward", folder / "forward.py")
    forward = importlib.util.module_from_spec(module)
    module.loader.exec_module(forward)
    numpy_policy = forward.Policy(folder)
    carry0, act = trained.learner.greedy(state)
    greedy = jax.jit(jax.vmap(act))
    env = trained.exp.env
    c_ref = jnp.broadcast_to(carry0, (batch,) + carry0.shape)
    c_jax = np.zeros([batch] + spec["carry"]["shape"][1:], spec["carry"]["dtype"])
    c_np = numpy_policy.initial_carry(batch)
    for t in range(steps):
        obs = jax.random.normal(jax.random.PRNGKey(t), (batch, env.n_agents, env.obs_dim))
        c_ref, a_ref = greedy(c_ref, obs)
        c_jax, a_jax = policy.call(c_jax, np.asarray(obs))
        c_np, a_np = numpy_policy(c_np, np.asarray(obs))
        np.testing.assert_array_equal(np.asarray(a_jax), np.asarray(a_ref))
        if np.issubdtype(np.asarray(a_ref).dtype, np.integer):
            np.testing.assert_array_equal(a_np, np.asarray(a_ref))
        else:
            np.testing.assert_allclose(a_np, np.asarray(a_ref), rtol=1e-4, atol=1e-5)
    # the numpy pass refuses what the artifact refuses: another agent count, no batch axis,
    # a non-finite observation, a carry of another batch
    n, d = env.n_agents, env.obs_dim
    good = np.zeros((batch, n, d), np.float32)
    shape = rf"obs must be \[B, {n}, {d}\]"
    for obs, carry, message in [
        (np.zeros((batch, n + 1, d), np.float32), c_np, shape),
        (np.zeros((n, d), np.float32), c_np, shape),
        (np.where(np.arange(d) == 0, np.nan, good), c_np, "NaN or inf"),
        (good, numpy_policy.initial_carry(batch + 1), r"carry must be \["),
    ]:
        with pytest.raises(ValueError, match=message):
            numpy_policy(carry, obs)


def test_export_of_a_run_acts_as_its_greedy_policy(run, tmp_path, capsys):
    from pse_jax.export import main as export_main
    from pse_jax.trained import load_trained

    out = tmp_path / "policy"
    assert export_main([str(run), "--out", str(out), "--seed-index", "1"]) == 0
    assert {p.name for p in out.iterdir()} == {
        "policy.jax",
        "policy.json",
        "weights.npz",
        "forward.py",
    }
    trained = load_trained(run)
    _check_exported_equals_greedy(trained, trained.seed_state(1), out)
    assert export_main([str(run), "--out", str(out)]) == 2  # not an empty folder
    assert export_main([str(run), "--out", str(tmp_path / "p2"), "--seed-index", "7"]) == 2
    assert not (tmp_path / "p2").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 2
        and "is not an empty folder" in err[0]
        and "seed index must be in [0, 2)" in err[1]
    ), err


@pytest.mark.slow  # two more learners to compile; the MLP's export is checked in the default run
@pytest.mark.parametrize(
    "overrides",
    [
        ["env=wildlife", "pse=none", "alg.recurrent=true", "alg.gru_features=16"],  # the GRU
        [
            "env=cooperative_navigation",
            "pse=none",
            "env.actions=continuous",
        ],  # the Gaussian policy's mean
    ],
)
def test_exported_gru_and_gaussian_policies_act_as_greedy(overrides, tmp_path):
    from pse_jax.experiment import build, compose
    from pse_jax.export import write_export
    from pse_jax.trained import TrainedRun

    exp = build(compose(overrides + ["seeds=1"]))
    learner = exp.learner()
    states = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.PRNGKey(0), 1))
    trained = TrainedRun(path=tmp_path, exp=exp, learner=learner, states=states, update=0)
    write_export(trained, 0, tmp_path / "policy")
    _check_exported_equals_greedy(trained, trained.seed_state(0), tmp_path / "policy")


# ----------------------------------------------------------------------------------------------
# logger=tensorboard
# ----------------------------------------------------------------------------------------------


def _scalars(event_dir):
    """``{tag: [(step, value)]}`` of the event files in ``event_dir`` (TFRecord framing: length,
    its CRC, the serialized Event, its CRC)."""
    import struct

    from tensorboardX.proto import event_pb2

    out = {}
    for path in sorted(event_dir.iterdir()):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def test_tensorboard_events_hold_the_csv_columns_per_seed(run):
    """The shared run trained with ``logger=tensorboard``."""
    import csv

    out = run
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    for seed in (0, 1):
        scalars = _scalars(out / "tensorboard" / f"seed{seed}")
        mine = [r for r in rows if int(r["seed"]) == seed]
        assert set(scalars) == {k for k in mine[0] if k not in ("seed", "update", "env_steps")}
        for name, points in scalars.items():
            expected = [
                (int(r["env_steps"]), float(r[name])) for r in mine if np.isfinite(float(r[name]))
            ]
            assert [s for s, _ in points] == [s for s, _ in expected], name
            np.testing.assert_allclose(
                [v for _, v in points], [v for _, v in expected], rtol=1e-6, err_msg=name
            )


# ----------------------------------------------------------------------------------------------
# logger=wandb (offline)
# ----------------------------------------------------------------------------------------------


def test_wandb_runs_hold_the_csv_columns_per_seed(run, tmp_path, monkeypatch):
    """The shared run's rows through ``WandbLog`` with wandb offline: one wandb run per seed,
    grouped by the run folder, the resolved config and the folder's path as config, every CSV
    column under its name against env_steps, and the same wandb runs again on resume."""
    import csv
    import shutil

    import wandb

    from pse_jax.wandb_log import WandbLog, run_id

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    folder = tmp_path / "run"
    folder.mkdir()
    shutil.copy(run / "config.yaml", folder / "config.yaml")
    rows = [
        {k: float(v) if k not in ("seed", "update") else int(v) for k, v in r.items()}
        for r in csv.DictReader(open(run / "metrics.csv"))
    ]
    inits, logged, real_init = [], {}, wandb.init

    def init(**kwargs):
        inits.append(kwargs)
        started = real_init(**kwargs)
        real_log = started.log

        def log(data):
            logged.setdefault(kwargs["id"], []).append(data)
            return real_log(data)

        started.log = log
        return started

    monkeypatch.setattr(wandb, "init", init)
    log = WandbLog(folder)
    log.write(rows)
    log.close()
    assert [i["id"] for i in inits] == [run_id(folder, 0), run_id(folder, 1)]
    assert {i["group"] for i in inits} == {"run"} and inits[1]["name"] == "run-seed1"
    assert inits[0]["config"]["alg"]["name"] == "mappo"
    assert inits[0]["config"]["run_dir"] == str(folder.resolve())
    for seed in (0, 1):
        mine = [r for r in rows if r["seed"] == seed]
        points = logged[run_id(folder, seed)]
        assert [p["env_steps"] for p in points] == [r["env_steps"] for r in mine]
        for p, r in zip(points, mine):
            kept = {k: v for k, v in r.items() if k not in ("seed", "update") and np.isfinite(v)}
            assert p == kept
    assert sorted(p.name.split("-")[-1] for p in (folder / "wandb").glob("offline-run-*")) == [
        "seed0",
        "seed1",
    ]
    assert run_id(folder, 0) == run_id(Path(str(folder) + "/."), 0)  # stable: resume appends


def test_logger_wandb_without_wandb_names_the_extra(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    assert train(["logger=wandb", f"out={tmp_path / 'r'}", *TINY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['error: logger=wandb needs wandb: pip install -e ".[wandb]"'], err


@pytest.mark.slow  # a training run of its own
def test_train_with_logger_wandb_end_to_end(tmp_path, monkeypatch):
    """A run with logger=wandb (offline) and its resume: every segment logs to the wandb run of
    each seed's id (``wandb sync`` joins them)."""
    from pse_jax.wandb_log import run_id

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "r"
    assert train(["env=wildlife", "pse=none", "logger=wandb", f"out={out}", *TINY]) == 0
    assert train([f"resume={out}", "total_steps=400"]) == 0
    for seed in (0, 1):
        files = list((out / "wandb").glob(f"offline-run-*-{run_id(out, seed)}/*.wandb"))
        assert files and all(f.stat().st_size > 0 for f in files)
    assert len(list((out / "wandb").glob("offline-run-*"))) in (2, 4)  # a folder per seed/segment
