"""The Threefry lowering ``pse_jax`` registers for CPU: the same bits, no loop."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax._src import prng

import pse_jax

# Random123's known answers for Threefry-2x32 with 20 rounds: (key, counter) -> output
KNOWN = [
    ((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
    ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
    ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
]


@pytest.mark.parametrize("key, count, expected", KNOWN)
def test_threefry_known_answers(key, count, expected):
    out = jax.jit(prng.threefry_2x32)(np.uint32(key), np.uint32(count))
    assert tuple(int(x) for x in np.asarray(out)) == expected


def test_importing_pse_jax_leaves_jax_as_it_was():
    """A library must not change its host's compilation on import: a fresh process that imports
    pse_jax still lowers a random draw as JAX's rolled loop; the CLIs' call changes it."""
    code = (
        "import jax, pse_jax\n"
        "f = jax.jit(lambda k: jax.random.normal(k, (3,))).lower(jax.random.PRNGKey(0))\n"
        "assert 'while' in f.compile().as_text()\n"
        "assert pse_jax.use_unrolled_threefry_on_cpu()\n"
        "f = jax.jit(lambda k: jax.random.uniform(k, (3,))).lower(jax.random.PRNGKey(0))\n"
        "assert 'while' not in f.compile().as_text()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PSE_JAX_ROLLED_THREEFRY"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_random_draws_compile_without_a_loop():
    assert pse_jax.use_unrolled_threefry_on_cpu()  # the suite's conftest registered it
    hlo = (
        jax.jit(lambda k: jax.random.normal(k, (3,)))
        .lower(jax.random.PRNGKey(0))
        .compile()
        .as_text()
    )
    assert "while" not in hlo


def test_large_hashes_with_batched_keys_keep_the_loop():
    """A vmapped draw with one key per env at thousands of envs keeps JAX's rolled loop; the
    same number of draws from one key is unrolled. Both give the same bits as one draw per key."""
    keys = jax.random.split(jax.random.PRNGKey(1), 8192)
    draw = jax.jit(jax.vmap(lambda k: jax.random.uniform(k, (6,))))
    assert "while" in draw.lower(keys).compile().as_text()
    one_key = jax.jit(lambda k: jax.random.uniform(k, (8192, 6)))
    assert "while" not in one_key.lower(keys[0]).compile().as_text()
    np.testing.assert_array_equal(
        np.asarray(draw(keys))[[0, 4097]],
        np.stack([jax.random.uniform(keys[i], (6,)) for i in (0, 4097)]),
    )
