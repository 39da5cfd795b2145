"""Group laws, representation matrices and error messages of ``pse_jax.symmetry``."""

import chex
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.wildlife import WildlifeMonitoring
from pse_jax.symmetry import (
    MOVES_5,
    Grid,
    GroupError,
    Invariant,
    Vec2,
    build_group,
    check_layout,
    grid_permutation,
    move_action_matrix,
    planar_group,
    validate_group,
)

R90 = np.array([[0, -1], [1, 0]])  # counter-clockwise quarter turn
FLIP = np.array([[1, 0], [0, -1]])  # reflection across the x axis
GROUP_SIZES = {"trivial": 1, "c2": 2, "c4": 4, "d4": 8}


@pytest.fixture(scope="module")
def env():
    return WildlifeMonitoring()


def _index_of(mats, m):
    hits = [i for i in range(len(mats)) if np.array_equal(mats[i], m)]
    assert len(hits) == 1, f"{m.tolist()} found {len(hits)} times"
    return hits[0]


# ----------------------------------------------------------------------------------------------
# planar groups
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["trivial", "c2", "c4", "d4"])
def test_planar_group_laws(name):
    mats, names = planar_group(name)
    n = GROUP_SIZES[name]
    chex.assert_shape(mats, (n, 2, 2))
    assert len(names) == n and names[0] == "e"
    np.testing.assert_array_equal(mats[0], np.eye(2))
    # distinct elements, closure, inverses, orthogonality, integer entries
    assert len({m.tobytes() for m in mats}) == n
    for a in mats:
        np.testing.assert_array_equal(a @ a.T, np.eye(2))
        _index_of(mats, np.linalg.inv(a).round().astype(mats.dtype))
        for b in mats:
            _index_of(mats, a @ b)


def test_planar_group_elements():
    c4, _ = planar_group("c4")
    np.testing.assert_array_equal(c4[1], R90)
    np.testing.assert_array_equal(c4[2], -np.eye(2))
    c2, _ = planar_group("c2")
    np.testing.assert_array_equal(c2[1], -np.eye(2))
    d4, names = planar_group("d4")
    assert names[4] == "f"
    np.testing.assert_array_equal(d4[4], FLIP)
    # d4 has 4 rotations (det +1) and 4 reflections (det -1)
    dets = np.round(np.linalg.det(d4)).astype(int)
    assert sorted(dets.tolist()) == [-1] * 4 + [1] * 4


@pytest.mark.parametrize("name", ["c4", "trivial", "c2", "d4"])
def test_built_group_laws(env, name):
    G = env.group(name)
    n = GROUP_SIZES[name]
    assert G.size == n and G.discrete
    vec = np.asarray(G.vec)
    table = np.asarray(G.table)
    inverse = np.asarray(G.inverse)
    reps = {"obs": np.asarray(G.obs), "state": np.asarray(G.state), "action": np.asarray(G.action)}
    chex.assert_shape(G.vec, (n, 2, 2))
    chex.assert_shape(G.obs, (n, env.obs_dim, env.obs_dim))
    chex.assert_shape(G.state, (n, env.state_dim, env.state_dim))
    chex.assert_shape(G.action, (n, 5, 5))
    chex.assert_shape(G.table, (n, n))
    chex.assert_shape(G.inverse, (n,))
    # identity at 0
    np.testing.assert_array_equal(vec[0], np.eye(2))
    np.testing.assert_array_equal(table[0], np.arange(n))
    np.testing.assert_array_equal(table[:, 0], np.arange(n))
    # closure via table, each row of the table a permutation (Latin square)
    for g in range(n):
        assert sorted(table[g].tolist()) == list(range(n))
        assert sorted(table[:, g].tolist()) == list(range(n))
        for h in range(n):
            np.testing.assert_array_equal(vec[g] @ vec[h], vec[table[g, h]])
        assert table[g, inverse[g]] == 0 and table[inverse[g], g] == 0
        np.testing.assert_array_equal(vec[g] @ vec[inverse[g]], np.eye(2))
    for what, mats in reps.items():
        d = mats.shape[-1]
        np.testing.assert_array_equal(mats[0], np.eye(d), err_msg=what)
        for g in range(n):
            np.testing.assert_allclose(
                mats[g] @ mats[g].T, np.eye(d), atol=1e-6, err_msg=f"{what} {g}"
            )
            for h in range(n):
                np.testing.assert_allclose(
                    mats[g] @ mats[h], mats[table[g, h]], atol=1e-6, err_msg=f"{what} {g} {h}"
                )
    # obs/state/action matrices are permutation-or-rotation: entries in {-1, 0, 1}
    for what, mats in reps.items():
        assert set(np.unique(mats).tolist()) <= {-1.0, 0.0, 1.0}, what
    # action matrices are permutation matrices; action_perm reads them off
    act = reps["action"]
    np.testing.assert_array_equal(act.sum(axis=1), np.ones((n, 5)))
    perm = np.asarray(G.action_perm)
    for g in range(n):
        np.testing.assert_array_equal(act[g][perm[g], np.arange(5)], np.ones(5))


def test_c4_obs_matrix_blocks(env):
    """The obs matrix of r90 is R90 on each 2-D vector block and a cell permutation on the grid."""
    G = env.group("c4")
    m = np.asarray(G.obs[1])
    k = 2 * env.n_agents  # poacher + (n-1) others, each a Vec2
    for j in range(0, k, 2):
        np.testing.assert_array_equal(m[j : j + 2, j : j + 2], R90)
    np.testing.assert_array_equal(m[:k, k:], 0)
    np.testing.assert_array_equal(m[k:, :k], 0)
    grid = m[k:, k:]
    cells = env.size**2
    np.testing.assert_array_equal(grid[:cells, cells:], 0)  # channels do not mix
    one = np.zeros((cells, cells))
    one[grid_permutation(env.size, R90), np.arange(cells)] = 1
    np.testing.assert_array_equal(grid[:cells, :cells], one)
    np.testing.assert_array_equal(grid[cells:, cells:], one)
    # time is invariant in the global state
    assert float(G.state[1][-1, -1]) == 1.0


# ----------------------------------------------------------------------------------------------
# grid permutations and move actions
# ----------------------------------------------------------------------------------------------


def test_grid_permutation_3x3_quarter_turn():
    # Cell (x, y) has flat index 3x + y; the centre is (1, 1). R90 sends the centred offset
    # (x-1, y-1) to (-(y-1), x-1), i.e. cell (x, y) -> (2 - y, x), index 3(2 - y) + x:
    #   0=(0,0)->(2,0)=6   1=(0,1)->(1,0)=3   2=(0,2)->(0,0)=0
    #   3=(1,0)->(2,1)=7   4=(1,1)->(1,1)=4   5=(1,2)->(0,1)=1
    #   6=(2,0)->(2,2)=8   7=(2,1)->(1,2)=5   8=(2,2)->(0,2)=2
    expected = np.array([6, 3, 0, 7, 4, 1, 8, 5, 2])
    np.testing.assert_array_equal(grid_permutation(3, R90), expected)
    # a half turn: (x, y) -> (2 - x, 2 - y), i.e. i -> 8 - i
    np.testing.assert_array_equal(grid_permutation(3, R90 @ R90), 8 - np.arange(9))
    # the reflection across x: (x, y) -> (x, 2 - y)
    np.testing.assert_array_equal(grid_permutation(3, FLIP), np.array([2, 1, 0, 5, 4, 3, 8, 7, 6]))


def test_grid_matrix_moves_pixel():
    """Grid.matrix sends a one-hot at cell i to a one-hot at perm[i] (not perm^-1)."""
    m = Grid("g", 3).matrix(R90)
    x = np.zeros(9)
    x[0] = 1.0  # cell (0, 0) -> (2, 0) = 6
    np.testing.assert_array_equal(m @ x, np.eye(9)[6])


@settings(max_examples=25, deadline=None)
@given(size=st.integers(1, 7), k=st.integers(0, 7))
def test_grid_permutation_is_permutation(size, k):
    d4, _ = planar_group("d4")
    rot = d4[k]
    perm = grid_permutation(size, rot)
    chex.assert_shape(perm, (size * size,))
    assert sorted(perm.tolist()) == list(range(size * size))
    # consistent with rotating coordinates about the centre
    c = (size - 1) / 2
    for i in range(size * size):
        x, y = divmod(i, size)
        nx, ny = rot @ np.array([x - c, y - c]) + c
        assert perm[i] == int(round(nx)) * size + int(round(ny))


@settings(max_examples=20, deadline=None)
@given(size=st.integers(1, 7), g=st.integers(0, 7), h=st.integers(0, 7))
def test_grid_permutation_composes(size, g, h):
    d4, _ = planar_group("d4")
    pg, ph = grid_permutation(size, d4[g]), grid_permutation(size, d4[h])
    # applying h first, then g, equals applying g @ h
    np.testing.assert_array_equal(pg[ph], grid_permutation(size, d4[g] @ d4[h]))


def test_move_action_matrix_quarter_turn():
    # actions: 0 stay (0,0), 1 up (0,1), 2 right (1,0), 3 down (0,-1), 4 left (-1,0).
    # R90 (x, y) -> (-y, x): up (0,1)->(-1,0) left; right (1,0)->(0,1) up;
    # down (0,-1)->(1,0) right; left (-1,0)->(0,-1) down; stay fixed.
    k = move_action_matrix(MOVES_5, R90)
    expected_perm = [0, 4, 1, 2, 3]
    expected = np.zeros((5, 5))
    expected[expected_perm, np.arange(5)] = 1
    np.testing.assert_array_equal(k, expected)
    for a, b in enumerate(expected_perm):
        np.testing.assert_array_equal(k @ np.eye(5)[a], np.eye(5)[b])
        np.testing.assert_array_equal(MOVES_5[b], R90 @ MOVES_5[a])


def test_move_action_matrix_reflection_swaps_up_down():
    d4, names = planar_group("d4")
    assert names[4] == "f"
    k = move_action_matrix(MOVES_5, d4[4])
    perm = np.argmax(k, axis=0)
    np.testing.assert_array_equal(perm, [0, 3, 2, 1, 4])  # up<->down, stay/right/left fixed


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


def test_layout_dim_mismatch_names_slices(env):
    layout = [Vec2("poacher"), Grid("grid", 3, channels=2), Invariant("time", 1)]  # 2 + 18 + 1 = 21
    with pytest.raises(
        GroupError, match=r"covers 21 features.*has 20.*poacher\[0:2\], grid\[2:20\], time\[20:21\]"
    ):
        check_layout(layout, 20, "observation")
    check_layout(layout, 21, "observation")  # no error
    with pytest.raises(GroupError, match=r"observation layout covers .*poacher\[0:2\]"):
        build_group(
            "c4",
            env.obs_layout(),
            env.state_layout(),
            lambda r: move_action_matrix(MOVES_5, r),
            env.obs_dim + 1,
            env.state_dim,
        )
    with pytest.raises(GroupError, match=r"global state layout .*time\["):
        build_group(
            "c4",
            env.obs_layout(),
            env.state_layout(),
            lambda r: move_action_matrix(MOVES_5, r),
            env.obs_dim,
            env.state_dim - 1,
        )


def test_unknown_group_name(env):
    with pytest.raises(GroupError, match=r"unknown group 'c3'.*trivial, c2, c4, d4"):
        planar_group("c3")
    with pytest.raises(GroupError, match="unknown group"):
        env.group("c6")
    assert issubclass(GroupError, ValueError)


def test_validate_group_not_closed():
    gens = np.stack([np.eye(2, dtype=int), R90])  # R90 @ R90 is missing
    with pytest.raises(GroupError, match=r"not closed: element 1 times element 1"):
        validate_group(gens, {})


def test_validate_group_identity_not_first():
    c4, _ = planar_group("c4")
    with pytest.raises(GroupError, match="element 0 of the group must be the identity"):
        validate_group(c4[[1, 0, 2, 3]], {})


def test_validate_group_repeated_element():
    gens = np.stack([np.eye(2, dtype=int), np.eye(2, dtype=int)])
    with pytest.raises(GroupError, match="repeated"):
        validate_group(gens, {})


def test_validate_group_rep_not_orthogonal():
    c2, _ = planar_group("c2")
    # M @ M = I, so this *is* a representation of C2, but M is not orthogonal
    m = np.array([[1.0, 1.0], [0.0, -1.0]])
    np.testing.assert_array_equal(m @ m, np.eye(2))
    with pytest.raises(GroupError, match="observation matrix of element 1 is not orthogonal"):
        validate_group(c2, {"observation": np.stack([np.eye(2), m])})


def test_validate_group_rep_not_homomorphism():
    c4, _ = planar_group("c4")
    p = np.array([[0.0, 1.0], [1.0, 0.0]])  # orthogonal, but [I, P, P, P] is not a rep of C4
    with pytest.raises(
        GroupError, match=r"action representation breaks closure: M\[1\] @ M\[1\] != M\[2\]"
    ):
        validate_group(c4, {"action": np.stack([np.eye(2), p, p, p])})


def test_validate_group_rep_wrong_count_and_identity():
    c4, _ = planar_group("c4")
    with pytest.raises(GroupError, match="has 2 matrices, the group has 4"):
        validate_group(c4, {"observation": np.stack([np.eye(2)] * 2)})
    with pytest.raises(GroupError, match="identity element is not the identity"):
        validate_group(c4, {"observation": np.stack([-np.eye(2)] * 4)})


def test_validate_group_returns_table():
    c4, _ = planar_group("c4")
    table, inverse = validate_group(c4, {"v": c4.astype(float)})
    # quarter turns add modulo 4
    np.testing.assert_array_equal(table, (np.arange(4)[:, None] + np.arange(4)[None]) % 4)
    np.testing.assert_array_equal(inverse, [0, 3, 2, 1])


def test_move_set_not_closed():
    diag = np.array([[0, 0], [1, 1]])  # R90 (1,1) = (-1,1) is not an action
    with pytest.raises(GroupError, match=r"move set is not closed.*\[-1, 1\].*action 1"):
        move_action_matrix(diag, R90)
    with pytest.raises(GroupError, match="move set is not closed"):
        move_action_matrix(MOVES_5[:3], R90)  # stay, up, right: no left
