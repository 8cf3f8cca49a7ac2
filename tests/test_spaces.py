"""State indexing: exact, reversible indices for finite spaces and a capped growing index for the rest."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from gymnasium import spaces

from rltab.errors import RltabError
from rltab.spaces import (
    DiscreteIndex,
    GrowingIndex,
    RadixIndex,
    StateCapError,
    index_from_state,
    is_single,
    make_index,
)

FINITE = {
    "discrete-start": spaces.Discrete(5, start=-2),
    "tuple-blackjack": spaces.Tuple((spaces.Discrete(32), spaces.Discrete(11), spaces.Discrete(2))),
    "dict": spaces.Dict({"b": spaces.Discrete(3, start=1), "a": spaces.MultiBinary(2)}),
    "multidiscrete": spaces.MultiDiscrete([3, 4], start=[1, -1]),
    "multibinary": spaces.MultiBinary((2, 2)),
    "int-box": spaces.Box(low=np.array([-1, 0]), high=np.array([1, 3]), dtype=np.int32),
    "nested": spaces.Tuple((spaces.Discrete(2), spaces.Dict({"x": spaces.MultiDiscrete([2, 3])}))),
}


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(np.asarray(a), np.asarray(b)) and np.asarray(a).dtype == np.asarray(b).dtype


@pytest.mark.parametrize("name", FINITE)
def test_finite_spaces_index_every_value_once_and_back(name):
    space = FINITE[name]
    index = make_index(space, max_states=10_000)
    assert index.exact and isinstance(index, (DiscreteIndex, RadixIndex))
    rows = [index.observation(row) for row in range(index.n_states)]
    assert all(space.contains(obs) for obs in rows)  # every row is a value of the space
    assert [index.index(obs) for obs in rows] == list(range(index.n_states))  # and the index inverts it
    space.seed(0)
    for _ in range(50):
        obs = space.sample()
        assert same(index.observation(index.index(obs)), obs)
    assert index_from_state(space, index.state()).n_states == index.n_states


def test_sizes_are_the_product_of_the_parts_first_part_most_significant():
    index = make_index(FINITE["tuple-blackjack"], 10_000)
    assert index.n_states == 32 * 11 * 2 and index.sizes == (32, 11, 2)
    assert index.index((0, 0, 1)) == 1 and index.index((1, 0, 0)) == 22 and index.index((31, 10, 1)) == 703
    assert index.observation(703) == (31, 10, 1)
    assert make_index(FINITE["discrete-start"], 10).index(-2) == 0


def test_batches_from_a_vec_env_index_like_single_observations():
    space = FINITE["tuple-blackjack"]
    index = make_index(space, 10_000)
    observations = [(4, 10, 0), (21, 1, 1), (13, 5, 0)]
    batch = tuple(np.array(column) for column in zip(*observations, strict=True))  # DummyVecEnv's layout
    assert index.indices(batch, 3).tolist() == [index.index(obs) for obs in observations]
    dict_space = FINITE["dict"]
    dict_index = make_index(dict_space, 100)
    dict_obs = [{"a": np.array([0, 1], np.int8), "b": 3}, {"a": np.array([1, 1], np.int8), "b": 1}]
    dict_batch = {"a": np.stack([o["a"] for o in dict_obs]), "b": np.array([o["b"] for o in dict_obs])}
    assert dict_index.indices(dict_batch, 2).tolist() == [dict_index.index(o) for o in dict_obs]


def test_an_observation_outside_the_space_is_refused():
    index = make_index(FINITE["multidiscrete"], 100)
    with pytest.raises(RltabError, match="outside the observation space"):
        index.index(np.array([0, 0]))  # start is [1, -1]


def test_spaces_too_large_or_not_finite_get_a_growing_index():
    image = spaces.Box(0, 255, (7, 7, 3), np.uint8)  # finite, but 256**147 values
    assert isinstance(make_index(image, 1000), GrowingIndex)
    assert isinstance(make_index(spaces.Box(-1.0, 1.0, (2,)), 1000), GrowingIndex)
    assert isinstance(make_index(spaces.Box(0, 2, (2,), np.int64), 8), GrowingIndex)  # 9 values > 8 rows
    assert isinstance(make_index(spaces.Box(0, 2, (2,), np.int64), 9), RadixIndex)
    text = spaces.Dict({"direction": spaces.Discrete(4), "mission": spaces.Text(20)})
    assert isinstance(make_index(text, 1000), GrowingIndex)


@pytest.mark.parametrize(
    "space",
    [
        spaces.Box(np.iinfo(np.int64).min, np.iinfo(np.int64).max, (2,), np.int64),  # 2**64 values: int64 wraps to 0
        spaces.Box(0, 2**63, (1,), np.uint64),
        spaces.Box(-(2**62), 2**62, (1,), np.int64),
        spaces.Box(2**63, 2**63 + 5, (1,), np.uint64),  # six values, but past what an int64 row can hold
    ],
)
def test_integer_boxes_wider_than_int64_count_their_values_exactly(space):
    index = make_index(space, 1000)
    assert isinstance(index, GrowingIndex) and index.n_states == 1000
    assert [index.index(space.low), index.index(space.high), index.index(space.low)] == [0, 1, 0]


def test_growing_index_rows_in_order_of_first_sight_and_save_round_trip():
    space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    index = make_index(space, max_states=3)
    a, b = np.array([0.5, -0.5], np.float32), np.array([0.25, 0.0], np.float32)
    assert [index.index(a), index.index(b), index.index(a.copy())] == [0, 1, 0]
    assert index.size == 2 and index.n_states == 3
    assert same(index.observation(1), b)
    assert index.lookup(np.stack([b, -a]), 2).tolist() == [1, -1]  # never seen: -1, and no new row
    assert index.size == 2
    restored = index_from_state(space, index.state())
    assert isinstance(restored, GrowingIndex) and restored.n_states == 3
    assert [restored.index(b), restored.index(a)] == [1, 0]
    assert restored.index(-a) == 2


def test_growing_index_tells_apart_dtypes_and_structures_and_text():
    space = spaces.Dict({"direction": spaces.Discrete(4), "mission": spaces.Text(20)})
    index = make_index(space, 100)
    rows = [
        index.index({"direction": 0, "mission": "go"}),
        index.index({"direction": 1, "mission": "go"}),
        index.index({"direction": 0, "mission": "get"}),
        index.index({"mission": "go", "direction": 0}),
    ]
    assert rows == [0, 1, 2, 0]
    assert GrowingIndex.key(np.int64(1)) != GrowingIndex.key(np.int32(1))
    assert GrowingIndex.key((1, (2, 3))) != GrowingIndex.key(((1, 2), 3))


def test_the_cap_is_one_clear_error():
    index = make_index(spaces.Box(-1.0, 1.0, (1,)), max_states=2)
    index.index(np.array([0.1], np.float32))
    index.index(np.array([0.2], np.float32))
    with pytest.raises(StateCapError, match=r"more than algo.max_states = 2 distinct observations"):
        index.index(np.array([0.3], np.float32))
    assert index.size == 2


def test_a_saved_index_must_fit_the_space():
    state = make_index(spaces.Discrete(4), 10).state()
    with pytest.raises(RltabError, match="does not fit the space"):
        index_from_state(spaces.Discrete(5), state)
    grid = list(itertools.product(range(2), range(3)))
    radix = make_index(spaces.MultiDiscrete([2, 3]), 10)
    assert [tuple(radix.observation(r)) for r in range(6)] == grid


def test_single_observations_are_told_from_batches_by_shape():
    from rltab.spaces import batch_size

    box = spaces.Box(-1.0, 1.0, (4,))
    assert is_single(box, np.full(4, 9.0)) and not is_single(box, np.zeros((3, 4)))  # outside the bounds: still one
    blackjack = FINITE["tuple-blackjack"]
    assert is_single(blackjack, (20, 5, 0)) and not is_single(blackjack, (np.arange(3), np.arange(3), np.zeros(3)))
    assert batch_size(blackjack, (np.arange(3), np.arange(3), np.zeros(3))) == 3
    assert batch_size(FINITE["dict"], {"a": np.zeros((2, 2)), "b": np.ones(2)}) == 2


def test_an_index_on_a_space_only_its_env_can_rebuild_saves_without_it():
    """A space rltab cannot write as plain data (an env's own class) is saved as None; loading needs the env."""

    class Mission(spaces.Space):
        def contains(self, x):
            return isinstance(x, str)

    space = spaces.Dict({"mission": Mission(), "direction": spaces.Discrete(4)})
    index = make_index(space, 100)
    state = index.state()
    assert state["space"] is None and state["kind"] == index.kind
    with pytest.raises(RltabError, match="load it with its env"):
        index_from_state(None, state)
    assert index_from_state(space, state).n_states == index.n_states


def test_continuous_spaces_are_told_apart():
    from rltab.spaces import is_continuous

    assert is_continuous(spaces.Box(-1.0, 1.0, (2,)))
    assert is_continuous(spaces.Dict({"image": spaces.Box(0, 255, (2,), np.uint8), "x": spaces.Box(0.0, 1.0)}))
    assert not is_continuous(spaces.Box(0, 255, (3, 3), np.uint8))  # images: integers, each value its own row
    assert not is_continuous(spaces.Tuple((spaces.Discrete(32), spaces.Discrete(11), spaces.Discrete(2))))
    assert is_continuous(spaces.Sequence(spaces.Box(0.0, 1.0))) and not is_continuous(
        spaces.Sequence(spaces.Discrete(3))
    )


def test_an_algorithm_on_continuous_observations_warns_where_the_model_is_made():
    """CartPole trains without error, filling rows of states never seen twice: say so at once, not silently."""
    import warnings

    import gymnasium as gym

    from rltab import QLearning

    with pytest.warns(UserWarning, match=r"^the observations \(Box holding real numbers\) are continuous") as caught:
        QLearning("TabularPolicy", gym.make("CartPole-v1"))
    assert caught[0].filename == __file__  # pointed at the caller's line
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        QLearning("TabularPolicy", gym.make("Blackjack-v1"))  # finite: indexed exactly, nothing to warn of


def test_observations_to_index_in_a_vec_env_that_is_not_a_dummy_one_are_refused_with_the_way_out():
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from rltab import QLearning

    env = VecMonitor(DummyVecEnv([lambda: gym.make("Blackjack-v1")]))
    with pytest.raises(ValueError, match=r"^observations of a Tuple space are turned into table rows only in a plain"):
        QLearning("TabularPolicy", env)
    model = QLearning("TabularPolicy", DummyVecEnv([lambda: gym.make("Blackjack-v1")]), seed=0)
    assert model.env.observation_space.n == model.state_index.n_states  # indexed, as the message says


def test_a_tuple_observation_given_as_a_list_is_one_observation():
    """Blackjack's (20, 5, 0) as JSON or a user writes it: [20, 5, 0] was read as a batch and failed in len()."""
    import gymnasium as gym

    from rltab import QLearning

    model = QLearning("TabularPolicy", gym.make("Blackjack-v1"), seed=0).learn(3000)
    for observation in [(20, 5, 0), (12, 10, 1), (4, 1, 0)]:
        assert (
            model.predict(list(observation), deterministic=True)[0] == model.predict(observation, deterministic=True)[0]
        )
        assert model.predict(list(observation), deterministic=True)[0].shape == ()
    assert not is_single(spaces.Tuple((spaces.Discrete(2), spaces.Discrete(2))), [0, 1, 0])  # wrong length


def test_a_saved_index_belongs_to_its_own_space_only():
    """Discrete(3, start=10) and Discrete(3, start=5) index alike in kind and size; their rows are other states."""
    saved = make_index(spaces.Discrete(3, start=10), 100).state()
    assert index_from_state(spaces.Discrete(3, start=10), saved).start == 10
    with pytest.raises(RltabError, match=r"does not fit the space Discrete\(3, start=5\)"):
        index_from_state(spaces.Discrete(3, start=5), saved)
