"""The PPO ratio of augmented samples, worked out by hand, and how the MAPPO learner wires it.

A linear-softmax policy ``pi(a | o) = softmax(W o)_a`` on a 2-D observation with the four moves
and stay, under C4: ``L_g`` rotates ``o`` by ``g`` quarter turns, ``K_g`` sends each move to the
rotated move. The expected ratios below are computed from those definitions with explicit
rotations and a hand-written move table, not with the library's group matrices.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core
from pse_jax import pse as P
from pse_jax.pse import PSEConfig
from pse_jax.symmetry import Vec2, build_group, move_action_matrix
from train.mappo import MAPPOConfig, make_learner, ppo_ratio
from train.policies import distribution

# actions: stay, up, right, down, left as displacements (x, y)
MOVES = np.array([[0, 0], [0, 1], [1, 0], [0, -1], [-1, 0]])
# a counter-clockwise quarter turn sends up -> left, right -> up, down -> right, left -> down
QUARTER = {0: 0, 1: 4, 2: 1, 3: 2, 4: 3}


def rotate(o, g):
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][g]
    return np.array([c * o[0] - s * o[1], s * o[0] + c * o[1]])


def move_image(a, g):
    for _ in range(g):
        a = QUARTER[a]
    return a


def log_softmax(z):
    z = np.asarray(z, np.float64)
    return z - np.log(np.exp(z - z.max()).sum()) - z.max()


W_OLD = np.array([[0.0, 0.0], [0.5, 1.0], [1.0, -0.5], [-0.3, 0.2], [0.2, 0.7]])  # behaviour policy
W_NEW = W_OLD + np.array(
    [[0.1, 0.0], [0.0, 0.2], [-0.2, 0.1], [0.0, 0.0], [0.3, -0.1]]
)  # after some steps
OBS, A = np.array([1.0, 2.0]), 2  # one sample: observation (1, 2), action "right"


@pytest.fixture(scope="module")
def group():
    return build_group("c4", [Vec2("o")], [Vec2("o")], lambda r: move_action_matrix(MOVES, r), 2, 2)


def hand_ratios():
    """``{mode: [G] ratios}`` from the definitions, in float64."""
    logp = lambda W, o, a: log_softmax(W @ o)[a]  # noqa: E731
    new = [logp(W_NEW, rotate(OBS, g), move_image(A, g)) for g in range(4)]  # log pi(K_g a | L_g o)
    old_real = logp(W_OLD, OBS, A)  # log pi_old(a | o)
    old_transformed = [logp(W_OLD, rotate(OBS, g), move_image(A, g)) for g in range(4)]
    return {
        "none": np.exp([new[0] - old_real]),
        "eq5": np.exp(np.array(new) - old_real),
        "transformed": np.exp(np.array(new) - np.array(old_transformed)),
    }


def test_hand_case_sanity():
    # the hand move table is the rotation of the displacements
    for a in range(5):
        np.testing.assert_array_equal(MOVES[QUARTER[a]], rotate(MOVES[a], 1))
    r = hand_ratios()
    # element 0 is the real sample: every mode agrees there
    assert r["eq5"][0] == pytest.approx(r["none"][0]) == pytest.approx(r["transformed"][0])
    # one value spelled out: identity, pi_new(right | (1, 2)) / pi_old(right | (1, 2))
    z_new, z_old = W_NEW @ OBS, W_OLD @ OBS
    by_hand = (math.exp(z_new[2]) / np.exp(z_new).sum()) / (
        math.exp(z_old[2]) / np.exp(z_old).sum()
    )
    assert r["none"][0] == pytest.approx(by_hand, rel=1e-12)
    # the policy is not equivariant, so eq. 5 and the transformed ratio differ off the identity
    assert np.all(np.abs(r["eq5"][1:] - r["transformed"][1:]) > 1e-3)


@pytest.mark.parametrize("mode", ["none", "da", "pse", "pse-transformed"])
def test_ratios_of_every_mode_match_the_hand_values(group, mode):
    """The library's path: augment the sample, score it with the new policy, divide by the
    behaviour log-probs the rollout would have recorded, as ``train.mappo`` does."""
    pcfg = PSEConfig(
        mode=mode.split("-")[0],
        weight=0.1,
        ratio="transformed" if mode.endswith("transformed") else "behaviour",
        # the ablation reads every element's behaviour stream
        images="all" if mode.endswith("transformed") else 1,
    )
    dist = distribution(core.Discrete(5))
    obs, action = jnp.asarray(OBS, jnp.float32)[None, None], jnp.asarray([[A]])  # [L=1, B=1, ...]
    if pcfg.augments:
        obs_g, action_g = (
            P.augment_obs(group, obs),
            P.augment_actions(group, action),
        )  # [G, 1, 1, ...]
    else:
        obs_g, action_g = obs[None], action[None]
    logits = lambda W, o: o @ jnp.asarray(W, jnp.float32).T  # noqa: E731
    logp = dist.log_prob(logits(W_NEW, obs_g), None, action_g)
    # what the rollout records: stream 0 always; every transformed stream only for this ratio
    streams = group.size if pcfg.transformed_ratio else 1
    behaviour = dist.log_prob(logits(W_OLD, obs_g[:streams]), None, action_g[:streams])
    got = np.asarray(ppo_ratio(logp, behaviour, pcfg.transformed_ratio))[:, 0, 0]
    expected = hand_ratios()[
        {"none": "none", "da": "eq5", "pse": "eq5", "pse-transformed": "transformed"}[mode]
    ]
    np.testing.assert_allclose(got, expected, rtol=2e-5)


def test_transformed_ratio_without_its_streams_is_refused():
    with pytest.raises(ValueError, match="behaviour streams"):
        ppo_ratio(jnp.zeros((4, 1, 1)), jnp.zeros((1, 1, 1)), True)


@pytest.fixture(scope="module")
def wildlife():
    return core.make("wildlife")


# none's and da's ratios are the learner's plain PPO ratio (also checked by hand above): -m slow
@pytest.mark.parametrize(
    "mode",
    [
        pytest.param("none", marks=pytest.mark.slow),
        pytest.param("da", marks=pytest.mark.slow),
        "pse",
        pytest.param("pse-transformed", marks=pytest.mark.slow),
    ],
)
def test_learner_first_step_ratios(wildlife, mode):
    """One epoch of one minibatch: the only gradient step is taken at the behaviour parameters.
    There the real ratio is exactly 1, so is the transformed ablation's; eq. 5's ratio of an image
    is ``pi(K_g a | L_g o) / pi(a | o)``, not 1 for a network that is not equivariant."""
    pcfg = PSEConfig(
        mode=mode.split("-")[0],
        weight=0.1,
        ratio="transformed" if mode.endswith("transformed") else "behaviour",
        # the ablation reads every element's behaviour stream
        images="all" if mode.endswith("transformed") else 1,
    )
    cfg = MAPPOConfig(
        total_steps=40,
        num_envs=2,
        rollout_len=20,
        update_epochs=1,
        num_minibatches=1,
        hidden=(16,),
        pse=pcfg,
    )
    learner = make_learner(cfg, wildlife)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    streams = (
        wildlife.group().size if pcfg.transformed_ratio else 1
    )  # feed-forward: no streams for eq. 5
    assert state.hidden.shape[0] == streams
    _, m = jax.jit(learner.update)(state)
    if mode in ("none", "pse-transformed"):
        assert (
            float(m["approx_kl"]) < 1e-9 and float(m["clip_frac"]) == 0.0
        )  # float32 rounding only
    else:
        # eq. 5: images are scored against pi_old(a | o); a fresh policy is near uniform, so the
        # ratios are near 1 (measured approx_kl 4.6e-5), yet far from rounding
        assert float(m["approx_kl"]) > 1e-6
