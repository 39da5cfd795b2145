"""Seed sharding: 2 seeds of MAPPO on 2 (forced host) devices equal the unsharded run (plain MAPPO:
the run axis is split the same way whatever the update computes; ``-m slow`` shards the default
PSE job through the CLI and a sweep)."""

import json
import os
import subprocess
import sys
import textwrap

import jax

from pse_jax.sharding import can_shard, seed_mesh, shard_seeds

CHILD = textwrap.dedent(
    """
    import json
    import jax, numpy as np
    from envs import core
    from pse_jax.pse import PSEConfig
    from pse_jax.sharding import can_shard, seed_mesh, shard_seeds
    from train import make_train
    from train.mappo import MAPPOConfig

    cfg = MAPPOConfig(total_steps=200, num_envs=4, rollout_len=25, update_epochs=1, num_minibatches=1, hidden=(16, 16), pse=PSEConfig(mode="none"))
    train = jax.jit(jax.vmap(make_train(cfg, core.make("wildlife"))))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    mesh = seed_mesh()
    sharded_out = train(shard_seeds(keys, mesh))
    plain_out = train(jax.device_put(keys, jax.devices()[0]))
    jax.block_until_ready((sharded_out, plain_out))

    def placement(x):
        return {"devices": sorted(d.id for d in x.sharding.device_set),
                "shard_rows": sorted(s.data.shape[0] for s in x.addressable_shards),
                "spec": str(getattr(x.sharding, "spec", None))}

    s_state, s_metrics = sharded_out
    p_state, p_metrics = plain_out
    diffs = {}
    for name, a, b in (("params", s_state.train.params, p_state.train.params), ("metrics", s_metrics, p_metrics)):
        pairs = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
        diffs[name] = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in pairs)
    equal = all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, equal_nan=True)
        for x, y in zip(jax.tree_util.tree_leaves(sharded_out), jax.tree_util.tree_leaves(plain_out))
    )
    try:
        shard_seeds(jax.random.split(keys[0], 3), mesh)
        odd_error = None
    except ValueError as e:
        odd_error = str(e)
    print("RESULT " + json.dumps({
        "devices": jax.device_count(),
        "params_placement": [placement(x) for x in jax.tree_util.tree_leaves(s_state.train.params)],
        "metric_placement": placement(s_metrics["episode_return"]),
        "plain_placement": placement(jax.tree_util.tree_leaves(p_state.train.params)[0]),
        "max_diff": diffs, "all_equal": equal, "odd_error": odd_error,
        "can_shard": [can_shard(n, mesh) for n in (1, 2, 3, 4)],
        "seeds_differ": not np.allclose(*np.asarray(jax.tree_util.tree_leaves(s_state.train.params)[0])),
    }))
    """
)


def test_two_devices_shard_seeds_and_match_unsharded():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    r = json.loads(line[len("RESULT ") :])
    assert r["devices"] == 2
    for p in r["params_placement"] + [r["metric_placement"]]:
        assert p["devices"] == [0, 1] and p["shard_rows"] == [1, 1], p  # one seed on each device
    assert r["plain_placement"]["devices"] == [0]
    assert r["all_equal"], r["max_diff"]
    assert r["seeds_differ"]  # the two seeds really are different runs
    assert r["odd_error"] and "3 seeds over 2 devices" in r["odd_error"]
    assert r["can_shard"] == [False, True, False, True]


def test_single_device_helpers():
    mesh = seed_mesh()
    assert mesh.axis_names == ("seeds",) and mesh.devices.size == jax.device_count()
    n = jax.device_count()
    assert can_shard(n) and can_shard(4 * n) and not can_shard(0)
    keys = shard_seeds({"k": jax.random.split(jax.random.PRNGKey(0), 2 * n), "s": jax.numpy.zeros(())}, mesh)
    assert keys["k"].sharding.spec == jax.sharding.PartitionSpec("seeds")
    assert keys["s"].sharding.spec == jax.sharding.PartitionSpec()
