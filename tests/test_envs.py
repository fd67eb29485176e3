"""WindyGrid: dynamics, registration, the vector env and the transition model."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scripttools import ROOT

import envs

UP, DOWN, LEFT, RIGHT = range(4)


def state(row, col):
    return row * 10 + col


def place(env, row, col):
    env.unwrapped.state = state(row, col)


def calm_env(**kwargs):
    env = gym.make("WindyGrid-v0", wind_prob=0.0, **kwargs)
    env.reset(seed=0)
    return env


def test_spaces_and_start():
    env = gym.make("WindyGrid-v0")
    obs, info = env.reset(seed=0)
    assert env.observation_space == gym.spaces.Discrete(100)
    assert env.action_space == gym.spaces.Discrete(4)
    assert obs == 0 and info == {"is_success": False}
    assert env.spec.max_episode_steps == 200


@pytest.mark.parametrize(
    "start, action, expected, reward, terminated",
    [
        ((5, 5), UP, (4, 5), -1.0, False),
        ((5, 5), DOWN, (6, 5), -1.0, False),
        ((5, 5), LEFT, (5, 4), -1.0, False),
        ((5, 5), RIGHT, (5, 6), -1.0, False),
        ((0, 3), DOWN, (1, 3), -50.0, True),  # into lava
        ((2, 6), UP, (1, 6), -50.0, True),
        ((1, 2), RIGHT, (1, 3), -50.0, True),
        ((9, 8), RIGHT, (9, 9), 100.0, True),  # onto the goal
        ((8, 9), DOWN, (9, 9), 100.0, True),
        ((0, 0), UP, (0, 0), -1.0, False),  # clipped at the borders
        ((0, 0), LEFT, (0, 0), -1.0, False),
        ((9, 0), DOWN, (9, 0), -1.0, False),
        ((4, 9), RIGHT, (4, 9), -1.0, False),
    ],
)
def test_deterministic_moves(start, action, expected, reward, terminated):
    env = calm_env()
    place(env, *start)
    obs, r, term, trunc, info = env.step(action)
    assert (obs, r, term, trunc) == (state(*expected), reward, terminated, False)
    assert info["is_success"] == (expected == (9, 9))


def test_wind_rate_and_direction():
    env = gym.make("WindyGrid-v0")
    env.reset(seed=123)
    n = 20_000
    for action, intended, sideways in [
        (UP, state(4, 5), {state(5, 4), state(5, 6)}),
        (RIGHT, state(5, 6), {state(4, 5), state(6, 5)}),
    ]:
        outcomes = []
        for _ in range(n):
            place(env, 5, 5)
            outcomes.append(env.step(action)[0])
        outcomes = np.array(outcomes)
        assert set(np.unique(outcomes)) == {intended, *sideways}
        sigma = np.sqrt(0.15 * 0.85 / n)
        assert abs(np.mean(outcomes != intended) - 0.15) < 4 * sigma
        for s in sideways:  # the two deflections are equally likely
            assert abs(np.mean(outcomes == s) - 0.075) < 4 * np.sqrt(0.075 * 0.925 / n)


def test_truncation_at_200_steps():
    env = gym.make("WindyGrid-v0")
    env.reset(seed=0)
    for step in range(1, 201):
        # Moving up along row 0 never reaches lava or the goal, wind or not.
        obs, reward, terminated, truncated, _ = env.step(UP)
        assert obs < 10 and reward == -1.0 and not terminated
        assert truncated == (step == 200)


def rollout(env, seed, steps=300):
    rng = np.random.default_rng(99)
    trajectory = [env.reset(seed=seed)[0]]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(4)))
        trajectory.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            trajectory.append(env.reset()[0])
    return trajectory


def test_seeding_reproduces_and_seeds_differ():
    env = gym.make("WindyGrid-v0")
    assert rollout(env, seed=7) == rollout(env, seed=7)
    assert rollout(env, seed=7) != rollout(env, seed=8)


def test_check_env_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for render_mode in [None, "ansi", "rgb_array"]:
            check_env(gym.make("WindyGrid-v0", render_mode=render_mode).unwrapped)
    assert [str(w.message) for w in caught] == []


def test_render_modes():
    env = gym.make("WindyGrid-v0", render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    rows = text.splitlines()
    assert len(rows) == 10 and all(len(row.split()) == 10 for row in rows)
    assert rows[0].split()[0] == "A" and rows[1].split()[3:7] == ["#"] * 4
    assert rows[9].split()[9] == "G"
    image = gym.make("WindyGrid-v0", render_mode="rgb_array")
    image.reset(seed=0)
    frame = image.render()
    assert frame.dtype == np.uint8 and frame.shape == (240, 240, 3)
    assert not np.array_equal(frame[12, 12], frame[12 + 24, 12 + 24])  # the agent is drawn


def test_constructor_arguments():
    env = gym.make(
        "WindyGrid-v0", size=5, goal=(4, 4), lava=((2, 2),), wind_prob=0.0, goal_reward=10.0
    )
    obs, _ = env.reset(seed=0)
    assert env.observation_space.n == 25 and obs == 0
    env.unwrapped.state = 19  # (3, 4)
    assert env.step(DOWN)[:3] == (24, 10.0, True)
    with pytest.raises(ValueError):
        envs.WindyGrid(goal=(10, 10))
    with pytest.raises(ValueError):
        envs.WindyGrid(wind_prob=1.5)
    with pytest.raises(ValueError):
        envs.WindyGrid(lava=((0, 0),))


def test_transition_model_matches_step():
    env = gym.make("WindyGrid-v0")
    model = env.unwrapped.P
    for s in range(100):
        for a in range(4):
            assert abs(sum(p for p, *_ in model[s][a]) - 1.0) < 1e-12
    assert model[state(9, 9)][UP] == [(1.0, state(9, 9), 0.0, True)]  # terminal states absorb
    env.reset(seed=5)
    n = 20_000
    for s, a in [(state(0, 2), DOWN), (state(1, 7), LEFT), (state(0, 0), UP)]:
        expected = {}
        for p, next_state, reward, terminated in model[s][a]:
            expected[next_state] = expected.get(next_state, 0.0) + p
            assert reward == env.unwrapped.reward[next_state]
            assert terminated == env.unwrapped.terminal[next_state]
        seen = []
        for _ in range(n):
            env.unwrapped.state = s
            seen.append(env.step(a)[0])
        for next_state, p in expected.items():
            assert abs(np.mean(np.array(seen) == next_state) - p) < 4 * np.sqrt(p * (1 - p) / n)


def finite_horizon_value(model, horizon, policy):
    """Plain backward induction: V_h(s) = sum_a pi(a|s) sum p (r + [not done] V_{h-1}(s'))."""
    values = [0.0] * 100
    for _ in range(horizon):
        q = [
            [
                sum(p * (r + (0.0 if t else values[n])) for p, n, r, t in model[s][a])
                for a in range(4)
            ]
            for s in range(100)
        ]
        values = [policy(q[s]) for s in range(100)]
    return values[0]


def test_exact_values_from_the_start():
    model = gym.make("WindyGrid-v0").unwrapped.P
    assert finite_horizon_value(model, 200, max) == pytest.approx(80.21, abs=0.005)
    assert finite_horizon_value(model, 200, lambda q: sum(q) / 4) == pytest.approx(
        -94.58, abs=0.005
    )


def test_vector_env_matches_single_env_under_one_seed():
    vector = gym.make_vec("WindyGrid-v0", num_envs=1)
    assert isinstance(vector.unwrapped, envs.WindyGridVectorEnv)
    single = gym.make("WindyGrid-v0")
    rng = np.random.default_rng(0)
    vector_obs, _ = vector.reset(seed=3)
    single_obs, _ = single.reset(seed=3)
    restarting = False
    for _ in range(2000):
        action = int(rng.integers(4))
        vector_obs, reward, terminated, truncated, _ = vector.step(np.array([action]))
        if restarting:  # next-step autoreset: this step only restarts the grid
            assert (vector_obs[0], reward[0], terminated[0], truncated[0]) == (0, 0.0, False, False)
            single_obs, _ = single.reset()
            # the vector env drew a wind sample for the ignored action; keep the streams aligned
            single.unwrapped._uniforms.pop()
        else:
            single_obs, single_reward, single_term, single_trunc, _ = single.step(action)
            assert (vector_obs[0], reward[0], terminated[0], truncated[0]) == (
                single_obs,
                single_reward,
                single_term,
                single_trunc,
            )
        restarting = terminated[0] or truncated[0]


def test_vector_env_steps_many_grids_with_the_same_dynamics():
    num_envs = 64
    vector = gym.make_vec("WindyGrid-v0", num_envs=num_envs)
    assert vector.observation_space.shape == (num_envs,)
    obs, _ = vector.reset(seed=0)
    assert (obs == 0).all()
    # Everyone moves right from the start: without wind all reach (0, 1); with it, 15% don't.
    moved = []
    for _ in range(200):
        vector.reset()
        obs, *_ = vector.step(np.full(num_envs, RIGHT))
        moved.append(obs)
    moved = np.concatenate(moved)
    assert set(np.unique(moved)) == {state(0, 0), state(0, 1), state(1, 0)}
    assert abs(np.mean(moved != state(0, 1)) - 0.15) < 4 * np.sqrt(0.15 * 0.85 / moved.size)

    calm = gym.make_vec("WindyGrid-v0", num_envs=3, wind_prob=0.0)
    calm.reset(seed=0)
    calm.unwrapped.state[:] = [state(0, 3), state(9, 8), state(5, 5)]
    obs, reward, terminated, truncated, info = calm.step(np.array([DOWN, RIGHT, UP]))
    assert obs.tolist() == [state(1, 3), state(9, 9), state(4, 5)]
    assert reward.tolist() == [-50.0, 100.0, -1.0]
    assert terminated.tolist() == [True, True, False] and not truncated.any()
    assert info["is_success"].tolist() == [False, True, False]
    obs, reward, terminated, truncated, _ = calm.step(np.array([UP, UP, UP]))
    assert obs.tolist() == [0, 0, state(3, 5)]  # the finished grids restart, ignoring the action
    assert reward.tolist() == [0.0, 0.0, -1.0] and not terminated.any()


def test_vector_env_truncates_at_the_registered_limit():
    vector = gym.make_vec("WindyGrid-v0", num_envs=2)
    vector.reset(seed=0)
    for step in range(1, 202):
        obs, reward, terminated, truncated, _ = vector.step(np.array([UP, UP]))
        assert not terminated.any()
        assert truncated.all() == (step == 200)
        if step == 201:
            assert (obs == 0).all() and (reward == 0).all() and not truncated.any()


def test_make_from_a_fresh_process():
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('envs:WindyGrid-v0')\n"
        "print(env.reset(seed=0)[0], env.unwrapped.__class__.__name__)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert result.stdout.split() == ["0", "WindyGrid"]


def test_make_reports_a_bad_id_in_one_line():
    with pytest.raises(SystemExit, match="error: cannot make environment 'NoSuchEnv-v0'"):
        envs.make("NoSuchEnv-v0")
