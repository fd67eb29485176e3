"""WindyGrid: dynamics, registration, the vector env and the transition model."""

import subprocess
import sys
import warnings
from pathlib import Path

import envs

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scripttools import ROOT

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


def test_make_shows_no_warning_on_the_way_to_an_error(recwarn):
    with pytest.raises(SystemExit, match="Taxi-v4"):
        envs.make("Taxi-v3")  # "out of date" before "deprecated": only the error is said
    assert not [w for w in recwarn if "Taxi" in str(w.message)]
    with pytest.warns(DeprecationWarning, match="out of date"):  # an env that is made warns
        envs.make("CartPole-v0")


def test_make_caps_only_a_single_env_without_a_time_limit():
    assert envs.make("CliffWalking-v1").spec.max_episode_steps == 1000  # it has none of its own
    assert envs.make("WindyGrid-v0").spec.max_episode_steps == 200  # its own limit stays
    assert envs.make("CliffWalking-v1", max_episode_steps=50).spec.max_episode_steps == 50
    cliff = envs.make("CliffWalking-v1")
    cliff.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated) and steps < 2000:  # up, into the wall: no end of its own
        *_, terminated, truncated, _ = cliff.step(0)
        steps += 1
    assert (steps, terminated, truncated) == (1000, False, True)
    assert envs.make("WindyGrid-v0", num_envs=2).max_episode_steps == 200  # vector envs as made


def test_make_refuses_spaces_the_script_cannot_handle_in_one_line(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["some_script.py"])
    discrete, box = gym.spaces.Discrete, gym.spaces.Box
    assert isinstance(envs.make("WindyGrid-v0", observations=discrete, actions=discrete), gym.Env)
    vector_env = envs.make("CartPole-v1", 2, observations=discrete | box, actions=discrete)
    assert vector_env.num_envs == 2  # a vector env is judged by its single spaces
    cases = [
        ("CartPole-v1", None, discrete, discrete, "Discrete observations and Discrete actions"),
        ("WindyGrid-v0", 3, box, box, "Box observations and Box actions"),
        ("Pendulum-v1", None, discrete | box, discrete, "Discrete or Box observations and"),
    ]
    for env_id, num_envs, observations, actions, needed in cases:
        with pytest.raises(SystemExit) as refused:
            envs.make(env_id, num_envs, observations=observations, actions=actions)
        message = str(refused.value.code)
        assert message.startswith(f"error: some_script.py needs {needed}") and "\n" not in message
        assert f"; {env_id} has " in message and message.endswith(" actions")


def test_exact_ruler_on_windygrid_and_frozenlake():
    ruler = envs.exact_ruler(gym.make("WindyGrid-v0"))
    assert ruler.horizon == 200 and ruler.optimum == pytest.approx(80.2079, abs=1e-4)
    assert ruler.expected_return(np.full((100, 4), 0.25)) == pytest.approx(-94.5849, abs=1e-4)
    lake = envs.exact_ruler(gym.make("FrozenLake-v1"))
    assert lake.horizon == 100 and lake.optimum == pytest.approx(0.744, abs=0.001)
    assert envs.exact_ruler(gym.make("CartPole-v1")) is None  # no model P


def test_greedy_actions_and_one_hot_tables_are_the_same_policy():
    ruler = envs.exact_ruler(gym.make("WindyGrid-v0"))
    actions = np.random.default_rng(0).integers(4, size=100)
    assert ruler.expected_return(actions) == ruler.expected_return(np.eye(4)[actions])


def test_exact_expected_return_matches_monte_carlo():
    env = gym.make("WindyGrid-v0")
    rng = np.random.default_rng(0)
    policy_actions = rng.integers(4, size=100)
    policy_actions[:50] = 1  # down through the first rows, so episodes do end
    exact = envs.exact_ruler(env).expected_return(policy_actions)
    evaluation = envs.evaluate(env, lambda obs: policy_actions[obs], 3000, seed=0)
    returns = evaluation["returns"]
    assert len(returns) == 3000 and evaluation["mean_return"] == pytest.approx(returns.mean())
    assert evaluation["std_return"] == pytest.approx(returns.std())
    assert abs(returns.mean() - exact) < 4 * returns.std() / np.sqrt(len(returns))


def test_backward_induction_stops_early_with_the_same_values():
    def full(env, horizon, policy):  # every step of the induction, no shortcut
        model, (n, a) = env.unwrapped.P, (env.observation_space.n, env.action_space.n)
        reward, go_on = np.zeros((n, a)), np.zeros((n, a, n))
        for s in range(n):
            for b in range(a):
                for prob, nxt, r, terminated in model[s][b]:
                    reward[s, b] += prob * r
                    go_on[s, b, nxt] += 0 if terminated else prob
        values = np.zeros(n)
        for _ in range(horizon):
            q = reward + go_on @ values
            values = q.max(1) if policy is None else (q * policy).sum(1)
        return env.unwrapped.initial_state_distrib @ values

    rng = np.random.default_rng(1)
    for env_id, cap in [("CliffWalking-v1", 3000), ("FrozenLake-v1", 500), ("WindyGrid-v0", 200)]:
        env = gym.make(env_id, max_episode_steps=cap)
        ruler, (n, a) = envs.exact_ruler(env), (env.observation_space.n, env.action_space.n)
        policies = [None, np.eye(a)[rng.integers(a, size=n)], rng.dirichlet(np.ones(a), size=n)]
        for policy in policies:
            assert ruler.expected_return(policy) == pytest.approx(full(env, cap, policy), rel=1e-9)
    # a policy that walks into the wall forever: -1 a step, 10^8 steps, no 10^8 iterations
    cliff = envs.exact_ruler(gym.make("CliffWalking-v1", max_episode_steps=100_000_000))
    assert cliff.optimum == -13.0
    assert cliff.expected_return(np.zeros(48, dtype=int)) == -100_000_000.0


def test_evaluate_reports_success_only_where_the_env_does():
    lake = envs.evaluate(gym.make("FrozenLake-v1"), lambda obs: 1, 20, seed=0)
    assert lake["success_rate"] is None  # FrozenLake's info has no is_success
    grid = envs.evaluate(gym.make("WindyGrid-v0"), lambda obs: 1, 5, seed=0)
    assert grid["success_rate"] == 0.0 and grid["mean_length"] > 1  # straight down: no goal


def test_policy_text_marks_unvisited_cells_and_leaves_the_terminal_ones():
    grid = envs.WindyGrid()
    visited = np.zeros(100, dtype=bool)
    visited[:10] = True
    rows = envs.policy_text(grid, np.full(100, RIGHT), visited).splitlines()
    assert rows[0] == " ".join(">" * 10) and rows[1].split()[3:7] == ["#"] * 4
    assert rows[9].split()[-1] == "G" and rows[5].split() == ["?"] * 10


def test_running_envs_py_shows_the_grid_and_its_exact_values():
    result = subprocess.run(
        [sys.executable, "envs.py"], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert "S . . ." in result.stdout and "# # # #" in result.stdout
    assert "optimum 80.21" in result.stdout and "uniform random policy -94.58" in result.stdout


def test_make_names_the_module_of_an_id_that_cannot_be_imported():
    # Gymnasium raises "module:Env-v0"'s import error again, without the module's name
    for num_envs in (None, 2):
        with pytest.raises(SystemExit, match="needs the Python package 'nomod', which is not"):
            envs.make("nomod:Foo-v0", num_envs)


def test_evaluations_print_their_progress_in_one_format(monkeypatch, capsys):
    monkeypatch.setattr(envs, "PROGRESS_SECONDS", 0.0)  # a line at every step, none waited for
    env = calm_env(max_episode_steps=3)
    result = envs.evaluate(env, lambda obs: UP, 2, seed=0)  # into the wall: -1 a step
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "[eval   0%] episode=0/2 steps=1 mean_return=nan"
    assert lines[-1] == "[eval  50%] episode=1/2 steps=6 mean_return=-3.00"
    assert result["mean_return"] == -3.0
    vector_env = envs.EvalProgress(envs.make("WindyGrid-v0", num_envs=3), episodes=5)
    vector_env.reset(seed=0)
    vector_env.add_episodes(np.array([1.0, 3.0]))
    vector_env.step(np.zeros(3, dtype=int))
    assert capsys.readouterr().out == "[eval  40%] episode=2/5 steps=3 mean_return=2.00\n"


def test_a_video_that_cannot_be_written_is_one_line_and_no_part_of_a_file(tmp_path, monkeypatch):
    from moviepy.video.io.ImageSequenceClip import ImageSequenceClip

    def full_disk(clip, path, **kwargs):  # moviepy's error: ffmpeg's log, no errno
        Path(path).touch()
        raise OSError("[out#0/mp4] Could not write header: No space left on device\n\nThe video")

    monkeypatch.setattr(ImageSequenceClip, "write_videofile", full_disk)
    env = envs.make("WindyGrid-v0", render_mode="rgb_array")
    with pytest.raises(SystemExit) as stop:
        envs.record_episodes(env, lambda obs: DOWN, str(tmp_path / "videos"), 2, seed=0)
    video = tmp_path / "videos" / "greedy-episode-0.mp4"
    assert str(stop.value.code).startswith(
        f"error: cannot write {video}: No space left on device ("
    )
    assert not list((tmp_path / "videos").iterdir())


def test_a_video_cut_short_without_an_error_is_one_line_and_no_part_of_a_file(
    tmp_path, monkeypatch
):
    from moviepy.video.io.ImageSequenceClip import ImageSequenceClip

    env = envs.make("WindyGrid-v0", render_mode="rgb_array")
    (video,) = envs.record_episodes(env, lambda obs: DOWN, str(tmp_path / "whole"), 1, seed=0)
    data = Path(video).read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 2])
    assert envs.whole_mp4(video) and not envs.whole_mp4(str(tmp_path / "cut.mp4"))

    def cut_short(clip, path, **kwargs):  # ffmpeg ended well on a full disk, its index unwritten
        Path(path).write_bytes(data[:-100])

    monkeypatch.setattr(ImageSequenceClip, "write_videofile", cut_short)
    with pytest.raises(SystemExit) as stop:
        envs.record_episodes(env, lambda obs: DOWN, str(tmp_path / "videos"), 2, seed=0)
    video = tmp_path / "videos" / "greedy-episode-0.mp4"
    assert str(stop.value.code).startswith(f"error: cannot write {video}: cut short (")
    assert not list((tmp_path / "videos").iterdir())
