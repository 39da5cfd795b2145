"""Seed sharding: 2 seeds of MAPPO on 2 (forced host) devices equal the unsharded run (plain MAPPO:
the run axis is split the same way whatever the update computes; ``-m slow``, with the default PSE
job through the CLI and a sweep; the default suite shards in tests/test_distributed.py)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from pse_jax.sharding import can_shard, seed_mesh, shard_seeds

SETUP = """
import jax
from envs import core
from pse_jax.pse import PSEConfig
from train import make_train
from train.mappo import MAPPOConfig

cfg = MAPPOConfig(total_steps=200, num_envs=4, rollout_len=25, update_epochs=1, num_minibatches=1,
                  hidden=(16, 16), pse=PSEConfig(mode="none"))
train = jax.jit(jax.vmap(make_train(cfg, core.make("wildlife"))))
keys = jax.random.split(jax.random.PRNGKey(0), 2)
"""

CHILD = SETUP + textwrap.dedent(
    """
    import json, sys
    import numpy as np
import pytest
    from pse_jax.sharding import can_shard, seed_mesh, shard_seeds

    mesh = seed_mesh()
    sharded_out = jax.block_until_ready(train(shard_seeds(keys, mesh)))
    # the unsharded run is the parent's, computed meanwhile in its own process
    leaves = jax.tree_util.tree_leaves(sharded_out)
    np.savez(sys.argv[1], *[np.asarray(x) for x in leaves])

    def placement(x):
        return {"devices": sorted(d.id for d in x.sharding.device_set),
                "shard_rows": sorted(s.data.shape[0] for s in x.addressable_shards),
                "spec": str(getattr(x.sharding, "spec", None))}

    s_state, s_metrics = sharded_out
    try:
        shard_seeds(jax.random.split(keys[0], 3), mesh)
        odd_error = None
    except ValueError as e:
        odd_error = str(e)
    print("RESULT " + json.dumps({
        "devices": jax.device_count(),
        "params_placement": [placement(x) for x in jax.tree_util.tree_leaves(s_state.train.params)],
        "metric_placement": placement(s_metrics["episode_return"]),
        "odd_error": odd_error,
        "can_shard": [can_shard(n, mesh) for n in (1, 2, 3, 4)],
        "seeds_differ": not np.allclose(
            *np.asarray(jax.tree_util.tree_leaves(s_state.train.params)[0])
        ),
    }))
    """
)


# the default suite shards runs over 2 devices in tests/test_distributed.py (one process of 2
# devices and a job of 2 processes train the same sweep, bit for bit)
@pytest.mark.slow
def test_two_devices_shard_seeds_and_match_unsharded(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = tmp_path / "sharded.npz"
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(out)], stdout=so, stderr=se, env=env
        )
        scope: dict = {}
        exec(
            SETUP, scope
        )  # the same program unsharded, on this process's one device, while the child runs
        plain = [np.asarray(x) for x in jax.tree_util.tree_leaves(scope["train"](scope["keys"]))]
        child.wait(timeout=300)
    stdout, stderr = (tmp_path / "stdout").read_text(), (tmp_path / "stderr").read_text()
    assert child.returncode == 0, stderr[-4000:]
    line = next(ln for ln in stdout.splitlines() if ln.startswith("RESULT "))
    r = json.loads(line[len("RESULT ") :])
    assert r["devices"] == 2
    for p in r["params_placement"] + [r["metric_placement"]]:
        assert p["devices"] == [0, 1] and p["shard_rows"] == [1, 1], p  # one seed on each device
    with np.load(out) as f:
        sharded = [f[f"arr_{i}"] for i in range(len(f.files))]
    assert len(sharded) == len(plain)
    for a, b in zip(sharded, plain):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert r["seeds_differ"]  # the two seeds really are different runs
    assert r["odd_error"] and "3 seeds over 2 devices" in r["odd_error"]
    assert r["can_shard"] == [False, True, False, True]


def test_single_device_helpers():
    mesh = seed_mesh()
    assert mesh.axis_names == ("seeds",) and mesh.devices.size == jax.device_count()
    n = jax.device_count()
    assert can_shard(n) and can_shard(4 * n) and not can_shard(0)
    keys = shard_seeds(
        {"k": jax.random.split(jax.random.PRNGKey(0), 2 * n), "s": jax.numpy.zeros(())}, mesh
    )
    assert keys["k"].sharding.spec == jax.sharding.PartitionSpec("seeds")
    assert keys["s"].sharding.spec == jax.sharding.PartitionSpec()
