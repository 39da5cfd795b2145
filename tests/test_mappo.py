"""MAPPO: every PSE mode runs, seeds vmap, a tiny budget learns, checkpoints round-trip."""

import chex
import jax
import numpy as np
import pytest
from xla_options import RUNTIME_HEAVY

from envs import core
from envs.rollout import random_policy_metrics
from pse_jax.pse import PSEConfig
from pse_jax.runs import RunFolder
from train import make_train
from train.mappo import MAPPOConfig, make_learner

SMALL = dict(num_envs=4, rollout_len=20, update_epochs=2, num_minibatches=2, hidden=(32, 32))


@pytest.fixture(scope="module")
def env():
    return core.make("wildlife")


# pse augments and adds the consistency loss on top of what none and da do: the default suite
# runs pse with a GRU (the feed-forward pse update is checked by
# test_pse_mappo_learns_on_a_tiny_budget), -m slow the rest of the grid
_SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "mode, recurrent",
    [
        pytest.param("none", False, marks=_SLOW),
        pytest.param("da", False, marks=_SLOW),
        pytest.param("pse", False, marks=_SLOW),
        pytest.param("none", True, marks=_SLOW),
        pytest.param("da", True, marks=_SLOW),
        # the default run's GRU PSE update is test_sampled_images.py's (the same update, D4)
        pytest.param("pse", True, marks=_SLOW),
    ],
)
def test_update_runs_and_is_finite(env, mode, recurrent):
    cfg = MAPPOConfig(
        total_steps=80,
        recurrent=recurrent,
        chunk_len=10,
        pse=PSEConfig(mode=mode, weight=0.1),
        **SMALL,
    )
    learner = make_learner(cfg, env)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    # eq. 5 needs no transformed behaviour streams, except for a GRU's transformed histories: the
    # real one and one drawn image's (pse.images=1)
    streams = 2 if mode != "none" and recurrent else 1
    chex.assert_shape(state.hidden, (streams, 4, env.n_agents, 64 if recurrent else 1))
    state, metrics = jax.jit(learner.update)(state)
    assert int(state.update) == 1
    for k in ("pg_loss", "value_loss", "entropy", "approx_kl", "grad_norm"):
        assert np.isfinite(metrics[k]), k
    if mode == "pse":
        assert metrics["consistency"] > 0  # a random network is not equivariant
    else:
        assert metrics["consistency"] == 0
    assert int(metrics["env_steps"]) == cfg.steps_per_update


@pytest.mark.slow  # every CLI test trains its seeds as one vmap (tests/test_cli.py)
def test_make_train_vmaps_over_seeds(env):
    cfg = MAPPOConfig(total_steps=160, pse=PSEConfig(mode="pse", weight=0.1), **SMALL)
    train = jax.jit(jax.vmap(make_train(cfg, env)))
    state, metrics = train(jax.random.split(jax.random.PRNGKey(1), 3))
    chex.assert_shape(metrics["pg_loss"], (3, cfg.num_updates))
    np.testing.assert_array_equal(np.asarray(state.update), [cfg.num_updates] * 3)
    # different seeds give different learners
    leaves = jax.tree_util.tree_leaves(state.train.params)
    assert not np.allclose(leaves[0][0], leaves[0][1])


def test_pse_mappo_learns_on_a_tiny_budget(env):
    """PSE-MAPPO beats the random policy's capture rate and time-to-capture within ~16k steps."""
    cfg = MAPPOConfig(
        total_steps=16_000, num_envs=8, rollout_len=100, pse=PSEConfig(mode="pse", weight=0.1)
    )
    _, metrics = jax.jit(make_train(cfg, env), compiler_options=RUNTIME_HEAVY)(
        jax.random.PRNGKey(0)
    )
    rand = jax.jit(lambda k: random_policy_metrics(env, env.default_params(), k))(
        jax.random.PRNGKey(3)
    )
    final_capture = float(np.mean(metrics["capture"][-3:]))
    final_length = float(np.mean(metrics["episode_length"][-3:]))
    assert final_capture > float(rand["capture"]) + 0.2, (final_capture, rand["capture"])
    assert final_length < 0.6 * float(rand["episode_length"]), (
        final_length,
        rand["episode_length"],
    )
    for k in ("pg_loss", "value_loss", "entropy", "approx_kl", "grad_norm", "consistency"):
        assert np.all(np.isfinite(metrics[k])), k
    assert metrics["consistency"][0] > 0  # a random network is not equivariant
    np.testing.assert_array_equal(
        metrics["env_steps"], np.arange(1, cfg.num_updates + 1) * cfg.steps_per_update
    )


# the CLI's resume tests (tests/test_cli.py) round-trip checkpoints in the default suite
@pytest.mark.slow
def test_checkpoint_round_trip_continues_identically(env, tmp_path):
    cfg = MAPPOConfig(total_steps=160, pse=PSEConfig(mode="pse", weight=0.1), **SMALL)
    learner = make_learner(cfg, env)
    init = jax.jit(jax.vmap(learner.init))
    update = jax.jit(jax.vmap(learner.update))
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    state, _ = update(init(keys))

    folder = RunFolder(tmp_path)
    manager = folder.checkpoint_manager()
    folder.save_checkpoint(manager, 1, state, {"note": "test"})
    step, restored, _ = folder.restore_checkpoint(
        folder.checkpoint_manager(), jax.eval_shape(init, keys)
    )
    assert step == 1
    chex.assert_trees_all_equal(jax.device_get(state), jax.device_get(restored))

    a, ma = update(state)
    b, mb = update(restored)
    chex.assert_trees_all_close(jax.device_get(a.train.params), jax.device_get(b.train.params))
    np.testing.assert_array_equal(ma["episode_return"], mb["episode_return"])


def test_bad_config_is_refused(env):
    with pytest.raises(ValueError, match="total_steps"):
        MAPPOConfig(total_steps=-1)
    with pytest.raises(ValueError, match="chunk_len"):
        MAPPOConfig(recurrent=True, rollout_len=25, chunk_len=10)
    with pytest.raises(ValueError, match="pse mode"):
        PSEConfig(mode="bogus")


@pytest.mark.slow
def test_runs_one_at_a_time_match_runs_vmapped(env):
    """``fit``'s compiled chunk gives every run the same result whether the runs are vmapped
    together or advanced one at a time (``lax.map``), to float rounding; and ``vmap_block``
    picks one at a time only for large gradient steps, on the CPU, unsharded."""
    from pse_jax.chunks import SEQUENTIAL_ROWS, chunk_program, vmap_block

    cfg = MAPPOConfig(total_steps=80, pse=PSEConfig(mode="da"), **{**SMALL, "update_epochs": 1})
    learner = make_learner(cfg, env)
    # the real sample and one drawn image (pse.images=1) of every agent of every env step
    assert learner.batch_rows == 2 * env.n_agents * 4 * 20 // 2
    states = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.PRNGKey(0), 3))
    vmapped, one_at_a_time = (jax.jit(chunk_program(learner, 1, 3, b))(states) for b in (3, 1))
    chex.assert_trees_all_close(one_at_a_time, vmapped, atol=1e-4, rtol=1e-4)
    assert int(one_at_a_time[0].update[0]) == 1
    big = learner._replace(batch_rows=SEQUENTIAL_ROWS)
    assert vmap_block(None, big, 4, sharded=False) == (1 if jax.default_backend() == "cpu" else 4)
    assert vmap_block(None, learner, 4, sharded=False) == 4
    assert vmap_block(None, big, 4, sharded=True) == 4
    assert (
        vmap_block(2, learner, 4, sharded=False) == 2
        and vmap_block(9, learner, 4, sharded=False) == 4
    )
