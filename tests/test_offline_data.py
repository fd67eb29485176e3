"""envs.py's logged data: the same episodes as a D4RL-layout pickle and as a Minari dataset
read alike, every bad file is one error line, the transitions of trajectories without next
observations, D4RL's normalised score; decision_transformer_train.py reads a Minari id."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from minari import create_dataset_from_buffers
from minari.data_collector.episode_buffer import EpisodeBuffer
from scripttools import run_in_process

import envs

MINARI_ID = "test/hopper/tiny-v0"
# (steps, how the episode ended): a time-limit cut is a truncation, never a termination
EPISODES = [(12, "terminated"), (9, "truncated"), (15, "terminated")]
OBS_SHAPE, ACTION_SHAPE = (11,), (3,)  # Hopper-v5's, checked in test_hopper_shapes


def episodes(seed=0):
    """Minari's layout of each episode: T + 1 observations, T actions, rewards and ends."""
    rng = np.random.default_rng(seed)
    result = []
    for steps, end in EPISODES:
        ends = {"terminations": np.zeros(steps, bool), "truncations": np.zeros(steps, bool)}
        ends["terminations" if end == "terminated" else "truncations"][-1] = True
        result.append(
            {
                "observations": rng.normal(size=(steps + 1, *OBS_SHAPE)),
                "actions": rng.uniform(-1, 1, (steps, *ACTION_SHAPE)).astype(np.float32),
                "rewards": rng.normal(1.0, 0.5, steps),
                **ends,
            }
        )
    return result


def d4rl_trajectories(seed=0):
    """The same episodes in D4RL's layout, as ppo_continuous_action.py --save-dataset writes."""
    return [
        {
            "observations": episode["observations"][:-1],
            "next_observations": episode["observations"][1:],
            "actions": episode["actions"],
            "rewards": episode["rewards"],
            "terminals": episode["terminations"],
            "timeouts": episode["truncations"],
        }
        for episode in episodes(seed)
    ]


def write_pickle(path, trajectories):
    path.write_bytes(pickle.dumps(trajectories))
    return str(path)


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A local Minari store holding MINARI_ID, written as Minari writes any dataset."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    buffers = [EpisodeBuffer(id=i, infos={}, **episode) for i, episode in enumerate(episodes())]
    with warnings.catch_warnings():  # its notes on the optional metadata left out
        warnings.simplefilter("ignore")
        create_dataset_from_buffers(
            MINARI_ID, buffers, env=gym.make("Hopper-v5"), algorithm_name="random",
            author="tests", author_email="tests@example.com", code_permalink="http://example.com",
        )  # fmt: skip
    return root


def one_error_line(call, *args) -> str:
    with pytest.raises(SystemExit) as exit_info:
        call(*args)
    text = str(exit_info.value)
    assert text.startswith("error: ") and "\n" not in text, text
    return text


def test_hopper_shapes():
    env = gym.make("Hopper-v5")
    assert (env.observation_space.shape, env.action_space.shape) == (OBS_SHAPE, ACTION_SHAPE)
    env.close()


def test_a_pickle_and_a_minari_dataset_of_the_same_episodes_are_the_same_data(store, tmp_path):
    path = write_pickle(tmp_path / "data.pkl", d4rl_trajectories())
    from_pickle, from_minari = envs.load_dataset(path), envs.load_dataset(MINARI_ID)
    for trajectories in (from_pickle, from_minari):
        envs.check_dataset(trajectories, MINARI_ID, OBS_SHAPE, ACTION_SHAPE)
    np.testing.assert_array_equal(
        envs.dataset_returns(from_pickle), [episode["rewards"].sum() for episode in episodes()]
    )
    np.testing.assert_array_equal(
        envs.dataset_returns(from_minari), envs.dataset_returns(from_pickle)
    )
    first, second = envs.transitions(from_pickle), envs.transitions(from_minari)
    assert list(first) == list(second) == ["obs", "actions", "rewards", "next_obs", "terminations"]
    steps = sum(steps for steps, _ in EPISODES)
    for key, values in first.items():
        assert values.dtype == second[key].dtype == (bool if key == "terminations" else np.float32)
        assert len(values) == steps, key  # next observations given: every step is kept
        np.testing.assert_array_equal(values, second[key], err_msg=key)
    # Each episode's last step: a termination where it terminated, none where it was cut.
    last_steps = np.cumsum([steps for steps, _ in EPISODES]) - 1
    assert np.flatnonzero(second["terminations"]).tolist() == [last_steps[0], last_steps[2]]
    # the cut episode's last next observation is the one Minari kept after its last action
    np.testing.assert_array_equal(
        second["next_obs"][last_steps[1]], episodes()[1]["observations"][-1].astype(np.float32)
    )


def test_a_minari_id_and_its_folder_read_alike(store):
    by_id = envs.load_dataset(MINARI_ID)
    for folder in (store / MINARI_ID, store / MINARI_ID / "data"):
        by_folder = envs.load_dataset(str(folder))
        assert len(by_folder) == len(by_id) == len(EPISODES)
        for a, b in zip(by_id, by_folder, strict=True):
            assert a.keys() == b.keys()
            for key in a:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
                assert a[key].dtype == b[key].dtype, key


def test_a_minari_id_not_stored_locally_names_the_download(store):
    text = one_error_line(envs.load_dataset, "D4RL/hopper/medium-v2")
    assert f"local store {store}" in text and text.endswith("minari download D4RL/hopper/medium-v2")


def good(steps=20, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.normal(size=(steps, *OBS_SHAPE)),
        "actions": rng.uniform(-1, 1, (steps, *ACTION_SHAPE)),
        "rewards": rng.normal(size=steps),
        "terminals": np.arange(steps) == steps - 1,
    }


def changed(key, change):
    """Two good trajectories, the second with `change(its key's values)` in place of them."""
    second = good(seed=1)
    second[key] = change(second[key].copy())
    return [good(), second]


def one_not_finite(step, value):
    """A change that puts `value` at the step's first entry."""

    def change(values):
        values[(step,) + (0,) * (values.ndim - 1)] = value
        return values

    return change


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (changed("observations", lambda v: v[:, :10]),
         "trajectory 1's observations have shape (20, 10), not (20, 11): the env's observations "
         "are (11,) a step"),
        (changed("actions", lambda v: v[:, :2]),
         "trajectory 1's actions have shape (20, 2), not (20, 3): the env's actions are (3,)"),
        (changed("actions", lambda v: v[:19]), "trajectory 1's actions have shape (19, 3), not"),
        (changed("observations", one_not_finite(4, np.nan)),
         "trajectory 1's observations at step 4 hold nan (NaN or infinite)"),
        (changed("rewards", one_not_finite(7, np.inf)),
         "trajectory 1's rewards at step 7 hold inf (NaN or infinite)"),
        (changed("actions", lambda v: np.where(np.arange(20)[:, None] >= 18, -np.inf, v)),
         "trajectory 1's actions at step 18 hold -inf (NaN or infinite; 5 more not finite)"),
        (b"", "cannot read --dataset DATA: the file is empty"),
        (pickle.dumps([good()])[:-50], "cannot read --dataset DATA: the file is truncated or no "
                                       "pickle"),
        ({"observations": np.zeros((3, 11))}, "--dataset DATA holds dict, not a non-empty list"),
        ([], "--dataset DATA holds list, not a non-empty list of trajectory dicts"),
        ([good(), [1.0, 2.0]], "trajectory 1 is no dict of observations, actions and rewards"),
        ([{**good(), "rewards": ["a"] * 20}], "trajectory 0's rewards are not numbers"),
        ([{**good(), "observations": [["x"] * 11] * 20}],
         "trajectory 0's observations are not numbers"),
        ([good(), good(steps=0)], "trajectory 1 has no steps"),
    ],
    ids=["obs-shape", "action-shape", "short-actions", "nan", "inf", "inf-more", "empty-file",
         "truncated", "dict", "empty-list", "not-a-dict", "strings", "string-obs", "no-steps"],
)  # fmt: skip
def test_bad_data_is_one_error_line(tmp_path, content, message):
    path = tmp_path / "data.pkl"
    path.write_bytes(content if isinstance(content, bytes) else pickle.dumps(content))

    def load_and_check(name):
        envs.check_dataset(envs.load_dataset(name), name, OBS_SHAPE, ACTION_SHAPE)

    text = one_error_line(load_and_check, str(path))
    assert message.replace("DATA", str(path)) in text, text
    if message.startswith("trajectory"):  # each names the dataset first
        assert text.startswith(f"error: --dataset {path}: trajectory "), text


def test_a_missing_file_is_one_error_line(tmp_path):
    for name in (str(tmp_path / "missing.pkl"), "missing.pkl", "./missing"):
        assert one_error_line(envs.load_dataset, name) == f"error: --dataset: no such file {name}"


def test_transitions_without_next_observations_read_the_following_step():
    trajectories = [
        {"observations": [[0.0], [1], [2]], "actions": [[0.5]] * 3, "rewards": [1.0, 2, 3],
         "terminals": [False, False, True]},
        # cut by a time limit: its last step's next observation is unknown, so it is left out
        {"observations": [[10.0], [11], [12], [13]], "actions": [[-0.5]] * 4,
         "rewards": [4.0, 5, 6, 7], "terminals": [False] * 4, "timeouts": [0, 0, 0, 1]},
        {"observations": [[20.0], [21]], "actions": [[0.0]] * 2, "rewards": [8.0, 9],
         "dones": [False, True]},  # older files' name of the terminals
    ]  # fmt: skip
    data = envs.transitions(trajectories)
    np.testing.assert_array_equal(data["obs"][:, 0], [0, 1, 2, 10, 11, 12, 20, 21])
    np.testing.assert_array_equal(data["next_obs"][:2, 0], [1, 2])  # the terminal's is unread
    np.testing.assert_array_equal(data["next_obs"][3:7, 0], [11, 12, 13, 21])
    np.testing.assert_array_equal(data["rewards"], [1, 2, 3, 4, 5, 6, 8, 9])
    np.testing.assert_array_equal(data["actions"][:, 0], [0.5] * 3 + [-0.5] * 3 + [0.0] * 2)
    assert data["terminations"].tolist() == [False, False, True, False, False, False, False, True]
    assert {key: values.dtype for key, values in data.items()} == {
        "obs": np.float32, "actions": np.float32, "rewards": np.float32, "next_obs": np.float32,
        "terminations": bool,
    }  # fmt: skip


def test_normalized_score_at_d4rls_hopper_references():
    random_return, expert_return = envs.D4RL_REFERENCES["Hopper"]
    assert (random_return, expert_return) == (-20.272305, 3234.3)  # D4RL's hopper
    assert envs.normalized_score("Hopper-v5", random_return) == pytest.approx(0.0, abs=1e-12)
    assert envs.normalized_score("Hopper-v5", expert_return) == pytest.approx(100.0)
    np.testing.assert_allclose(
        envs.normalized_score("Hopper-v5", np.array([random_return, expert_return])), [0, 100]
    )
    assert envs.normalized_score("CartPole-v1", 500.0) is None


def test_decision_transformer_train_reads_a_minari_id(store, tmp_path):
    result = run_in_process(
        "decision_transformer_train.py", "--dataset", MINARI_ID, "--total-updates", "2",
        "--hidden-size", "16", "--n-layer", "1", "--batch-size", "4", "--context", "3",
        "--warmup-updates", "1", "--eval-episodes", "1", "--max-episode-steps", "5",
        "--eval-interval", "0", "--target-return", "100", "--no-save-model",
        "--runs-dir", str(tmp_path / "runs"),
    )  # fmt: skip
    steps = sum(steps for steps, _ in EPISODES)
    assert f"dataset {MINARI_ID}: {len(EPISODES)} trajectories, {steps} steps" in result.stdout
    assert result.summary["updates"] == 2
