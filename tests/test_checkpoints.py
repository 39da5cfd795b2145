"""Reading a checkpoint written by an earlier version of the training state: after training,
the rollout's env state may differ (an env gained a metric); nothing else may."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from pse_jax.runs import CheckpointError, RunFolder


@struct.dataclass
class State:
    params: dict
    envs: dict


OLD = State(
    params={"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)},
    envs={"stats": {"risky_states": jnp.full((4,), 2.0)}, "t": jnp.arange(4)},
)


def abstract(state):
    return jax.eval_shape(lambda: state)


@pytest.fixture
def saved(tmp_path):
    folder = RunFolder(tmp_path)
    folder.save_checkpoint(folder.checkpoint_manager(), 7, OLD, {"note": "old"})
    return folder


def restore(folder, state, **kw):
    said = []
    out = folder.restore_checkpoint(
        folder.checkpoint_manager(), abstract(state), warn=said.append, **kw
    )
    return out, said


def test_a_metric_added_to_the_env_stats_starts_at_zero(saved):
    new = OLD.replace(
        envs={**OLD.envs, "stats": {**OLD.envs["stats"], "tipped_robots": jnp.ones(4)}}
    )
    (step, state, config), said = restore(saved, new, optional=("envs",))
    assert step == 7 and config == {"note": "old"}
    np.testing.assert_array_equal(state.params["w"], OLD.params["w"])
    np.testing.assert_array_equal(state.envs["stats"]["risky_states"], [2, 2, 2, 2])
    np.testing.assert_array_equal(state.envs["stats"]["tipped_robots"], [0, 0, 0, 0])
    assert state.envs["t"].dtype == OLD.envs["t"].dtype
    assert len(said) == 1 and "envs/stats/tipped_robots not in it" in said[0], said


def test_a_field_dropped_from_the_env_state_is_dropped(saved):
    new = OLD.replace(envs={"stats": OLD.envs["stats"]})
    (_, state, _), said = restore(saved, new, optional=("envs",))
    assert set(state.envs) == {"stats"} and "envs/t dropped" in said[0], said


def test_a_changed_policy_is_an_error_naming_the_field(saved):
    wider = OLD.replace(params={**OLD.params, "b": jnp.ones(5)})
    with pytest.raises(CheckpointError, match="params/b has shape"):
        restore(saved, wider, optional=("envs",))
    more = OLD.replace(params={**OLD.params, "g": jnp.ones(3)})
    with pytest.raises(CheckpointError, match="the checkpoint has no params/g"):
        restore(saved, more, optional=("envs",))
    fewer = OLD.replace(params={"w": OLD.params["w"]})
    with pytest.raises(
        CheckpointError, match="the checkpoint has params/b, which this code's state does not"
    ):
        restore(saved, fewer, optional=("envs",))


def test_resuming_accepts_no_difference(saved):
    new = OLD.replace(
        envs={**OLD.envs, "stats": {**OLD.envs["stats"], "tipped_robots": jnp.ones(4)}}
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CheckpointError, match="update 7"):
            restore(
                saved, new
            )  # no optional fields: training state and checkpoint must agree exactly
    (step, state, _), said = restore(saved, OLD)
    assert step == 7 and not said


def test_after_training_commands_say_an_unreadable_checkpoint_in_one_line(capsys):
    from pse_jax.cli import run_command
    from pse_jax.experiment import UsageError

    def unreadable():
        raise CheckpointError(
            "no checkpoint in runs/x/checkpoints can be read: update 3 (ValueError: ...)"
        )

    def bad_input():
        raise UsageError("episodes must be >= 1, got 0")

    assert run_command(unreadable) == 3
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: no checkpoint in runs/x/checkpoints can be read: update 3 (ValueError: ...)"
    ]
    assert run_command(bad_input) == 2 and run_command(lambda: None) == 0


def test_a_torn_last_metrics_row_is_dropped_and_missing_updates_are_named(tmp_path):
    """A crash mid-write leaves a last row without its line end (or with fields missing): it is
    left out when read and dropped when a resume rewrites the CSV; updates with no row (cut by
    hand) are named per seed."""
    from pse_jax.runs import RunFolder

    folder = RunFolder(tmp_path)
    folder.append_metrics(
        [{"seed": s, "update": u, "r": 0.5 * u} for u in (1, 2, 3) for s in (0, 1)]
    )
    with open(folder.metrics_path, "a") as f:
        f.write("0,4,2.")  # torn: the crash came mid-number
    rows = folder.read_metrics()
    assert len(rows) == 6 and rows[-1] == {"seed": 1, "update": 3, "r": 1.5}
    assert folder.truncate_metrics(3) == 1
    assert folder.metrics_path.read_text().endswith("\n") and len(folder.read_metrics()) == 6
    with open(folder.metrics_path, "a") as f:
        f.write("1,4\r\n")  # fields missing, line end written
    assert len(folder.read_metrics()) == 6
    lines = folder.metrics_path.read_text().splitlines(keepends=True)
    folder.metrics_path.write_text("".join(lines[:3] + lines[5:7]))  # update 2 of both seeds cut
    assert folder.missing_updates(3) == {0: [2], 1: [2]}


def test_plot_curves_keeps_each_run_colour_in_every_panel(tmp_path, monkeypatch):
    """A run that lacks a metric used to shift the colour cycle of that panel (an orange line
    labelled with one run drew another's data) and only the first panel had a legend."""
    import matplotlib.axes

    from pse_jax.runs import plot_curves

    drawn = []
    plot = matplotlib.axes.Axes.plot

    def spy(self, *args, **kwargs):
        lines = plot(self, *args, **kwargs)
        drawn.append((self, kwargs.get("label"), lines[0].get_color()))
        return lines

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    rows = lambda keys: [  # noqa: E731
        {"seed": s, "update": u, "env_steps": 10 * u, **{k: float(u) for k in keys}}
        for s in (0, 1)
        for u in (1, 2, 3)
    ]
    runs = [("N", rows(["a"])), ("Q", rows(["a", "b"])), ("M", rows(["a", "b"]))]
    plot_curves(runs, ["a", "b"], tmp_path / "c.png")
    colours = {}
    for _, label, colour in drawn:
        colours.setdefault(label.split(" ")[0], set()).add(colour)
    assert all(len(c) == 1 for c in colours.values()) and len(set.union(*colours.values())) == 3
    panels = {ax for ax, _, _ in drawn}
    assert len(panels) == 2 and all(ax.get_legend() is not None for ax in panels)


def test_a_full_disk_is_one_line_naming_the_file_and_the_space_needed(tmp_path, monkeypatch):
    """``NoSpace`` from the run folder's writes: the metrics rows (the OSError of the write), a
    checkpoint larger than the free space (seen before Orbax writes anything) and the summary."""
    import csv
    import errno
    import shutil

    from pse_jax.errors import NoSpace

    folder = RunFolder(tmp_path / "run")
    folder.path.mkdir()

    def no_space(*_, **__):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(csv.DictWriter, "writerows", no_space)
    with pytest.raises(NoSpace) as e:
        folder.append_metrics([{"update": 1, "return": 0.5}])
    assert f"writing {folder.metrics_path} (No space left on device)" in str(e.value)
    assert "the metrics rows needs about " in str(e.value)
    monkeypatch.undo()

    monkeypatch.setattr(shutil, "disk_usage", lambda _: shutil._ntuple_diskusage(10, 10, 0))
    state = {"w": jnp.zeros((256, 256))}
    with pytest.raises(NoSpace) as e:
        folder.save_checkpoint(folder.checkpoint_manager(), 7, state, {})
    message = str(e.value)
    assert f"writing {folder.path / 'checkpoints' / '7'} (0 bytes free)" in message, message
    assert "the checkpoint needs about 256.0 KiB" in message, message
    assert not (folder.path / "checkpoints" / "7").exists()

    monkeypatch.setattr(json, "dump", no_space)
    with pytest.raises(NoSpace, match="summary.json"):
        folder.write_summary({"a": 1})


def test_drawing_leaves_the_hosts_matplotlib_backend_as_it_is(tmp_path):
    """A notebook's inline backend (here: svg) survives the library's figures: they are drawn
    on ``matplotlib.figure.Figure`` without pyplot, never by ``matplotlib.use``."""
    import matplotlib

    from pse_jax.runs import plot_curves

    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        rows = [
            {"seed": s, "update": u, "env_steps": 100 * u, "episode_return": u}
            for s in range(2)
            for u in range(3)
        ]
        plot_curves([("a", rows)], ["episode_return"], tmp_path / "curves.png")
        assert matplotlib.get_backend() == "svg"
        assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        matplotlib.use(before)
