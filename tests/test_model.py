"""TabularModel extraction from gymnasium's toy-text envs, and refusal of envs that are not tabular."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.envs.toy_text.frozen_lake import generate_random_map
from scipy import sparse

import rltab  # noqa: F401  (registers rltab/GridWorld-v0)
from rltab.config import EnvConfig
from rltab.envs.factory import make_env, make_model
from rltab.errors import ConfigError, RltabError
from rltab.model import check_tabular, from_env
from rltab.planning import evaluate_policy_exact, value_iteration


def row_sums(matrix) -> np.ndarray:
    return np.asarray(matrix.sum(axis=1)).ravel()


def test_frozenlake_model():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    model = from_env(env)
    assert (model.n_states, model.n_actions) == (16, 4)
    assert model.env_id == "FrozenLake-v1"
    assert model.time_limit == 100
    assert model.action_arrows == ("←", "↓", "→", "↑")
    assert model.action_names == ("LEFT", "DOWN", "RIGHT", "UP")
    assert model.arrows(np.array([0, 1, 2, 3])) == ["←", "↓", "→", "↑"]
    assert model.grid_shape == (4, 4)
    assert "".join(model.cells.ravel()) == "SFFFFHFHFFFHHFFG"
    assert np.flatnonzero(model.goal).tolist() == [15]
    assert model.start.tolist() == [1.0] + [0.0] * 15
    # Every (s, a) distribution sums to 1, in the lists and in the matrix.
    np.testing.assert_allclose(np.add.reduceat(model.probs, model.offsets[:-1]), 1.0, atol=1e-12)
    np.testing.assert_allclose(row_sums(model.transitions), 1.0, atol=1e-12)
    # P[0][LEFT] lists state 0 twice (the slip into the top wall and the move into the left wall): merged.
    listed = [nxt for _, nxt, _, _ in env.unwrapped.P[0][0]]
    assert listed.count(0) == 2
    assert model.transitions.shape == (64, 16)
    assert model.transitions[0 * 4 + 0, 0] == pytest.approx(2 / 3)
    assert model.transitions[0 * 4 + 0, 4] == pytest.approx(1 / 3)
    # Holes and the goal are absorbing and terminal: nothing continues from them.
    for s in (5, 7, 11, 12, 15):
        assert model.continuing[s * 4 : s * 4 + 4].sum() == 0.0
    # The reward is paid on entering G: from 14 moving RIGHT, G with probability 1/3.
    assert model.expected_reward[14, 2] == pytest.approx(1 / 3)
    assert model.goal_entry[14, 2] == pytest.approx(1 / 3)
    # Outside G (whose self-loop "lands in G"), the expected reward is exactly the chance of entering G.
    np.testing.assert_allclose(model.expected_reward[:15], model.goal_entry[:15], atol=1e-15)
    assert model.goal_entry[15].tolist() == [1.0] * 4 and model.expected_reward[15].tolist() == [0.0] * 4
    assert isinstance(model.transitions, np.ndarray)


def test_frozenlake_reward_schedule_and_success_rate():
    env = gym.make("FrozenLake-v1", is_slippery=True, success_rate=0.5, reward_schedule=(2, -1, 0))
    model = from_env(env)
    # From 1 moving DOWN: intended (hole 5) with 0.5, perpendicular 0 and 2 with 0.25 each.
    assert model.transitions[1 * 4 + 1, 5] == pytest.approx(0.5)
    assert model.transitions[1 * 4 + 1, 0] == pytest.approx(0.25)
    assert model.transitions[1 * 4 + 1, 2] == pytest.approx(0.25)
    assert model.expected_reward[1, 1] == pytest.approx(-0.5)
    assert model.expected_reward[14, 2] == pytest.approx(2 * 0.5)


def test_cliffwalking_model():
    model = from_env(gym.make("CliffWalking-v1"))
    assert (model.n_states, model.n_actions) == (48, 4)
    assert model.action_arrows == ("↑", "→", "↓", "←")
    assert model.time_limit is None
    assert np.flatnonzero(model.goal).tolist() == [47]
    assert np.flatnonzero(model.start).tolist() == [36]
    assert model.grid_shape == (4, 12)
    assert model.cells[3, 0] == "S" and model.cells[3, 11] == "G"
    assert (model.cells[3, 1:11] == "H").all()
    # Stepping into the cliff costs -100 and goes back to the start without ending the episode.
    assert model.expected_reward[36, 1] == -100.0
    assert model.continuing[36 * 4 + 1, 36] == 1.0
    assert model.expected_reward[0, 0] == -1.0
    np.testing.assert_allclose(row_sums(model.transitions), 1.0)


def test_taxi_model():
    model = from_env(gym.make("Taxi-v4"))
    assert (model.n_states, model.n_actions) == (500, 6)
    assert model.time_limit == 200
    assert model.goal.sum() == 4
    assert model.action_arrows[:4] == ("↓", "↑", "→", "←")
    assert model.grid_shape is None and model.cells is None
    assert model.start.sum() == pytest.approx(1.0)
    assert (model.start > 0).sum() == 300  # taxi anywhere, passenger at one of 4 spots, destination elsewhere
    # Goal states are where a successful drop-off lands: the passenger (index) is at the destination.
    taxi = gym.make("Taxi-v4").unwrapped
    for state in np.flatnonzero(model.goal):
        _, _, passenger, destination = taxi.decode(int(state))
        assert passenger == destination
    np.testing.assert_allclose(row_sums(model.transitions), 1.0)


def test_gridworld_model():
    model = from_env(gym.make("rltab/GridWorld-v0"))
    assert model.env_id == "rltab/GridWorld-v0"
    assert model.time_limit == 100
    assert model.action_arrows == ("↑", "→", "↓", "←")
    assert np.flatnonzero(model.goal).tolist() == [8]
    assert not model.terminated.any()
    assert model.expected_reward[8].tolist() == [10.0] * 4
    assert model.expected_reward[5].tolist() == [-5.0] * 4


def test_time_limit_from_the_wrapper():
    model = from_env(gym.make("FrozenLake-v1", max_episode_steps=37))
    assert model.time_limit == 37
    assert from_env(gym.make("CliffWalking-v1", max_episode_steps=50)).time_limit == 50


def test_large_map_is_sparse():
    desc = generate_random_map(100, seed=0)
    env = gym.make("FrozenLake-v1", desc=desc, is_slippery=True)
    model = from_env(env)
    assert model.n_states == 10_000
    assert model.grid_shape == (100, 100)
    assert sparse.issparse(model.transitions) and sparse.issparse(model.continuing)
    assert model.transitions.shape == (40_000, 10_000)
    assert model.transitions.nnz <= len(model.probs) <= 3 * 40_000
    np.testing.assert_allclose(row_sums(model.transitions), 1.0, atol=1e-12)
    solution = value_iteration(model, 0.99, threshold=1e-8)
    assert solution.converged
    # A fixed point of the Bellman optimality operator, and a probability of reaching G.
    backup = (model.expected_reward + 0.99 * (model.continuing @ solution.values).reshape(10_000, 4)).max(axis=1)
    assert np.abs(backup - solution.values).max() < 1e-7
    assert solution.values.min() >= 0.0 and solution.values.max() <= 1.0
    assert solution.values[99 * 100 + 99] == 0.0  # G is terminal: nothing after it
    assert solution.values[0] > 0.0


def test_refuses_cartpole():
    with pytest.raises(RltabError, match=r"^CartPole-v1: CartPole-v1 has no transition model \(no table unwrapped"):
        from_env(gym.make("CartPole-v1"))


class ContinuousActions(gym.Env):
    observation_space = spaces.Discrete(3)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,))


class NoTable(gym.Env):
    """Discrete spaces, but no ``P``: it has dynamics, not a model."""

    observation_space = spaces.Discrete(4)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        return 0, 0.0, True, False, {}


class BadTable(NoTable):
    def __init__(self, scale: float = 1.0) -> None:
        self.P = {s: {a: [(0.5 * scale, s, 0.0, False)] for a in range(2)} for s in range(4)}


def test_refuses_box_action_space():
    with pytest.raises(RltabError) as info:
        from_env(ContinuousActions(), "my-env")
    assert str(info.value) == (
        "my-env: action_space is Box(shape=(1,), float32); "
        "rltab needs Discrete observation and action spaces (a tabular env)"
    )
    with pytest.raises(RltabError, match="action_space is Box"):
        check_tabular(ContinuousActions())


def test_refuses_discrete_env_without_table():
    with pytest.raises(RltabError) as info:
        from_env(NoTable(), "no-table")
    assert str(info.value) == "no-table: no-table has no transition model (no table unwrapped.P)"


def test_refuses_a_table_that_is_not_a_distribution():
    with pytest.raises(RltabError, match=r"probabilities of P\[0\]\[0\] sum to 0.5, not 1"):
        from_env(BadTable(), "bad")
    assert from_env(BadTable(scale=2.0), "good").probs.tolist() == [1.0] * 8


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ((1.0, 1, float("nan"), False), r"P\[1\]\[1\] has the entry \(1.0, 1, nan, False\), with a value that is not"),
        ((1.0, 1, float("inf"), False), r"P\[1\]\[1\] has the entry \(1.0, 1, inf, False\), with a value that is not"),
        ((1.0, 99, 0.0, False), r"P\[1\]\[1\] has the entry \(1.0, 99, 0.0, False\); a probability must be >= 0 and"),
        ((1.0, 1.5, 0.0, False), r"P\[1\]\[1\] has the entry \(1.0, 1.5, 0.0, False\); a probability must be"),
        ((1.0, 1, 0.0, 0.5), r"P\[1\]\[1\] has the entry \(1.0, 1, 0.0, 0.5\); terminated must be True or False"),
        ((np.float64(1.0), np.int64(1), 0.0, 2), r"P\[1\]\[1\] has the entry \(1.0, 1, 0.0, 2\); terminated must"),
    ],
)
def test_a_bad_entry_of_a_table_is_named(entry, message):
    """A nan reward used to pass, and value iteration then blamed rewards too large; the rest named no entry."""
    env = gym.make("FrozenLake-v1")
    env.unwrapped.P[1][1] = [entry]
    with pytest.raises(RltabError, match=f"^lake: {message}"):
        from_env(env, "lake")


def test_refuses_discrete_with_offset():
    class Shifted(NoTable):
        observation_space = spaces.Discrete(4, start=1)
        P: dict = {}

    with pytest.raises(RltabError, match="start=1"):
        from_env(Shifted(), "shifted")


# --- building env and model from a config section ------------------------------------------------------------


def test_make_model_from_config():
    env, model = make_model(EnvConfig(id="FrozenLake-v1", kwargs={"is_slippery": False}, max_episode_steps=30), "x")
    assert model.time_limit == 30 and env.spec.max_episode_steps == 30
    assert model.transitions[14 * 4 + 2, 15] == 1.0  # deterministic
    env.close()


def test_make_env_accepts_gymnasiums_module_form():
    env = make_env(EnvConfig(id="gymnasium.envs.toy_text:FrozenLake-v1"), "x.yaml")
    assert env.unwrapped.__class__.__name__ == "FrozenLakeEnv" and env.spec.max_episode_steps == 100
    with pytest.raises(ConfigError) as info:
        make_env(EnvConfig(id="no_such_module_here:Foo-v0"), "x.yaml")
    assert str(info.value) == (
        "x.yaml: env.id: cannot import 'no_such_module_here' for 'Foo-v0': No module named 'no_such_module_here'"
    )


@pytest.mark.parametrize(
    ("id_", "kwargs", "expected"),
    [
        ("Taxi-v9", {}, "env.id: unknown environment 'Taxi-v9'; did you mean Taxi-v4?"),
        ("NoSuchThing-v0", {}, "env.id: unknown environment 'NoSuchThing-v0'; see gymnasium.pprint_registry()"),
        ("Blackjack-v1", {}, "env.id: Blackjack-v1 has no transition model (no table unwrapped.P)"),
        ("FrozenLake-v1", {"map_name": "5x5"}, "env.kwargs.map_name: FrozenLake-v1 knows no '5x5'"),
        (
            "FrozenLake-v1",
            {"success_rate": 5},  # taken, but its P table is then no model: the kwargs are to blame, not the id
            "env.kwargs: FrozenLake-v1 made with them: P[0][0] has the entry (-2.0, 0, 0, False); a probability "
            "must be >= 0 and a next state in 0..15",
        ),
        (
            "rltab/GridWorld-v0",
            {"layout": ["S", "..G"]},
            "env.kwargs: rltab/GridWorld-v0 rejected its arguments: "
            "layout must be a non-empty list of strings of equal length",
        ),
    ],
)
def test_make_env_errors_are_one_line_on_the_right_key(id_, kwargs, expected):
    with pytest.raises(ConfigError) as info:
        make_model(EnvConfig(id=id_, kwargs=kwargs), "x.yaml")
    assert str(info.value) == f"x.yaml: {expected}"


CHAIN_P = np.array([np.eye(4, k=1) + np.eye(4, k=-3), np.eye(4)])  # action 0 steps forward, 1 stays
CHAIN_R = np.array([0.0, 0.0, 1.0, 0.0])


def chain(time_limit: int, max_episode_steps: int) -> gym.Env:
    """States 0 to 3, the goal 3 ends the episode: 3 steps forward from the start at the least."""
    return gym.make(
        "rltab/MDP-v0", P=CHAIN_P, R=CHAIN_R, terminal=[3], goal=[3], time_limit=time_limit,
        max_episode_steps=max_episode_steps,
    )  # fmt: skip


@pytest.mark.parametrize("own", [False, True])
def test_two_time_limits_the_one_that_cuts_episodes_counts(own):
    """Two ``TimeLimit`` wrappers, or one and the env's own limit (rltab/MDP-v0's ``time_limit``): the first to
    cut counts, for the model, both engines and the exact figures."""
    from rltab import QLearning

    for inner, outer in ((7, 30), (30, 7)):
        if own:
            env = gym.make(
                "rltab/MDP-v0", P=CHAIN_P, R=CHAIN_R, terminal=[3], time_limit=inner, max_episode_steps=outer
            )
        else:
            env = gym.wrappers.TimeLimit(gym.make("FrozenLake-v1", is_slippery=False, max_episode_steps=inner), outer)
        assert from_env(env).time_limit == 7
        for engine in ("python", "compiled"):
            model = QLearning(
                "TabularPolicy", env, seed=0, engine=engine, exploration_decay=1.0, exploration_final_eps=1.0
            )
            model.learn(2000)
            assert model.episode_history.lengths.max() == 7
    if own:
        chain = gym.make(
            "rltab/MDP-v0", P=CHAIN_P, R=CHAIN_R, terminal=[3], goal=[3], time_limit=2, max_episode_steps=9
        )
        forward = np.zeros(4, dtype=int)  # reaches the goal at the third step: after the env's own limit of 2
        assert evaluate_policy_exact(from_env(chain), forward).success == 0.0


def test_a_map_without_goal_cells_has_no_goals():
    env = gym.make("rltab/GridWorld-v0", layout=["S.H", "..."], terminal="H", rewards={"H": -1.0})
    model = from_env(env)
    assert not model.has_goals and not model.goal.any()


def test_an_env_that_starts_at_random_without_saying_where_is_refused():
    """Its model took one reset's state as the start: exact figures, the stuck-state search and the check that
    step follows P were all about another env."""

    class RandomStart(gym.Env):
        observation_space, action_space = spaces.Discrete(4), spaces.Discrete(1)
        P = {s: {0: [(1.0, s, 0.0, True)]} for s in range(4)}

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return int(self.np_random.integers(4)), {}

    with pytest.raises(RltabError, match=r"^random: resets start in different states \(0, 1, 2, 3 in 16 resets\)"):
        from_env(RandomStart(), "random")
    told = RandomStart()
    told.initial_state_distrib = np.full(4, 0.25)
    assert from_env(told, "told").start.tolist() == [0.25] * 4
