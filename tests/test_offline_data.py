"""envs.py's logged data: the same episodes as a D4RL-layout pickle and as a Minari dataset
read alike, every bad file is one error line, the transitions of trajectories without next
observations, D4RL's normalised score; decision_transformer_train.py reads a Minari id."""

import io
import math
import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import envs

import gymnasium as gym
import numpy as np
import pytest
import torch
from minari import create_dataset_from_buffers
from minari.data_collector.episode_buffer import EpisodeBuffer
from scripttools import assert_user_error, read_scalars, run_in_process
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import td3_bc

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
        # np.asarray(["False"], bool) is True: strings are refused before any cast
        (changed("terminals", lambda v: np.array([str(x) for x in v])),
         "trajectory 1's terminals are not numbers (<U5 values)"),
        (changed("terminals", lambda v: np.where(np.arange(20) == 3, np.nan, v)),
         "trajectory 1's terminals at step 3 hold nan: flags are booleans, or 0 and 1"),
        (changed("terminals", lambda v: v * 2.0), "terminals at step 19 hold 2.0: flags are"),
        ([good(), {**good(seed=1), "timeouts": np.full(20, 0.5)}],
         "trajectory 1's timeouts at step 0 hold 0.5: flags are booleans, or 0 and 1"),
        (changed("terminals", lambda v: np.arange(20) >= 5),
         "trajectory 1's terminals mark step 5 of 20 terminal: an episode ends there, so only "
         "its last step can be"),
        (changed("terminals", lambda v: v[:19]),
         "trajectory 1's terminals have shape (19,), not (20,): one a step"),
        # fits float64, overflows float32, the dtype training uses: inf, then NaN losses
        (changed("observations", one_not_finite(2, 1e39)),
         "trajectory 1's observations at step 2 hold 1e+39 (beyond float32's range)"),
        (changed("rewards", one_not_finite(5, -3e40)),
         "trajectory 1's rewards at step 5 hold -3e+40 (beyond float32's range)"),
        (changed("actions", lambda v: np.where(np.arange(20)[:, None] == 6, 3.5, v)),
         "trajectory 1's actions at step 6 hold 3.5 (dimension 0), outside the env's bounds "
         "[-1, 1]; 3 values outside in all"),
        ([{**good(), "observations": [[0.0] * 11] * 19 + [[0.0] * 10]}],
         "trajectory 0's observations are no array: rows of unequal size"),
    ],
    ids=["obs-shape", "action-shape", "short-actions", "nan", "inf", "inf-more", "empty-file",
         "truncated", "dict", "empty-list", "not-a-dict", "strings", "string-obs", "no-steps",
         "string-terminals", "nan-terminals", "terminals-2", "timeouts-half",
         "terminal-midway", "short-terminals", "obs-past-float32", "reward-past-float32",
         "action-out-of-bounds", "ragged"],
)  # fmt: skip
def test_bad_data_is_one_error_line(tmp_path, content, message):
    path = tmp_path / "data.pkl"
    path.write_bytes(content if isinstance(content, bytes) else pickle.dumps(content))
    box = gym.spaces.Box(-1.0, 1.0, ACTION_SHAPE)

    def load_and_check(name):
        envs.check_dataset(envs.load_dataset(name), name, OBS_SHAPE, ACTION_SHAPE, action_space=box)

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
    fingerprint = envs.dataset_fingerprint(envs.load_dataset(MINARI_ID))
    assert f"sha256:{fingerprint}" in result.stdout
    too_long = run_in_process(
        "decision_transformer_train.py", "--dataset", MINARI_ID, "--context", "5000", check=False
    )
    assert_user_error(too_long, "--context must be at most --max-episode-steps")
    assert result.summary["updates"] == 2


def test_integer_flags_and_actions_on_the_bounds_are_good_data():
    trajectory = good()
    trajectory["terminals"] = trajectory["terminals"].astype(np.int64)  # 0 and 1
    trajectory["timeouts"] = np.zeros(20)
    trajectory["actions"][0] = [-1.0, 1.0, np.float32(1.0)]
    box = gym.spaces.Box(-1.0, 1.0, ACTION_SHAPE)
    envs.check_dataset([trajectory], "ok.pkl", OBS_SHAPE, ACTION_SHAPE, action_space=box)
    assert envs.transitions([trajectory])["terminations"].tolist() == [False] * 19 + [True]


def test_a_minari_dataset_of_another_env_is_refused_naming_both(store):
    text = one_error_line(envs.load_dataset, MINARI_ID, "Walker2d-v5")
    assert text == (
        f"error: --dataset {MINARI_ID} was recorded in Hopper-v5, not in --env-id Walker2d-v5: "
        "evaluate it in the env it came from (--env-id Hopper-v5)"
    )
    assert len(envs.load_dataset(MINARI_ID, "Hopper-v5")) == len(EPISODES)


def test_no_usable_transition_and_too_little_memory_are_one_line(monkeypatch):
    one_step = {"observations": [[0.0]], "actions": [[0.0]], "rewards": [1.0], "terminals": [0]}
    text = one_error_line(envs.transitions, [one_step] * 3, "cut.pkl")
    assert text.startswith("error: --dataset cut.pkl has no transition to learn from")
    trajectories = [good(steps=50)] * 4
    real_open = open

    def tight_meminfo(path, *args, **kwargs):  # 10 kB available: less than the arrays need
        if path == "/proc/meminfo":
            return io.StringIO("MemTotal: 100 kB\nMemAvailable: 10 kB\n")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr("builtins.open", tight_meminfo)
    text = one_error_line(envs.transitions, trajectories, "big.pkl")
    needed = 2 * 200 * 4 * (2 * 11 + 3 + 1) / 1e6
    assert text == (
        f"error: --dataset big.pkl's 200 transitions needs {needed:,.0f} MB of memory; "
        "0 MB are available"
    )


def test_the_fingerprint_tells_data_apart_not_names(store, tmp_path):
    pickled = envs.load_dataset(write_pickle(tmp_path / "a.pkl", d4rl_trajectories()))
    fingerprint = envs.dataset_fingerprint(pickled)
    assert len(fingerprint) == 16 and int(fingerprint, 16) >= 0
    # the same episodes from Minari, or under another name: the same fingerprint
    assert envs.dataset_fingerprint(envs.load_dataset(MINARI_ID)) == fingerprint
    copy = envs.load_dataset(write_pickle(tmp_path / "b.pkl", d4rl_trajectories()))
    assert envs.dataset_fingerprint(copy) == fingerprint
    copy[1]["rewards"] = copy[1]["rewards"].copy()
    copy[1]["rewards"][3] += 1e-3  # one reward changed
    assert envs.dataset_fingerprint(copy) != fingerprint
    other = d4rl_trajectories()
    other[0]["terminals"] = np.zeros_like(other[0]["terminals"])  # one termination less
    assert envs.dataset_fingerprint(other) != fingerprint


def test_ctrl_c_before_training_is_one_line_and_exit_130(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", "import envs; raise KeyboardInterrupt"],
        capture_output=True, text=True, cwd=tmp_path,
        env={"PYTHONPATH": str(Path(envs.__file__).parent)},
    )  # fmt: skip
    assert (result.returncode, result.stderr) == (130, "interrupted before training began\n")


TINY_RUN = ["--hidden-sizes", "8", "--batch-size", "8", "--eval-interval", "0",
            "--eval-episodes", "1", "--max-episode-steps", "5"]  # fmt: skip


OFFLINE_SCRIPTS = ("td3_bc.py", "iql.py", "cql.py")


def test_a_short_offline_run_logs_its_losses_and_records_its_data(store, tmp_path):
    path = write_pickle(tmp_path / "data.pkl", d4rl_trajectories())
    fingerprint = envs.dataset_fingerprint(envs.load_dataset(path))
    # the same episodes as a pickle and from the Minari store: one fingerprint
    assert envs.dataset_fingerprint(envs.load_dataset(MINARI_ID)) == fingerprint
    # td3_bc.py from the pickle, iql.py and cql.py from the Minari store
    for script, name in zip(OFFLINE_SCRIPTS, (path, MINARI_ID, MINARI_ID), strict=True):
        runs = tmp_path / script
        result = run_in_process(
            script, "--dataset", name, "--total-updates", "20", *TINY_RUN, "--runs-dir", str(runs)
        )
        assert f"sha256:{fingerprint}" in result.stdout
        scalars = read_scalars(result.summary["run_dir"])
        # fewer updates than LOG_EVERY: the losses of the last update are still logged
        assert scalars["losses/qf_loss"][-1][0] == 20 and math.isfinite(
            scalars["losses/qf_loss"][-1][1]
        )
        accumulator = EventAccumulator(result.summary["run_dir"], size_guidance={"tensors": 0})
        accumulator.Reload()
        (event,) = accumulator.Tensors("dataset/text_summary")
        assert event.tensor_proto.string_val[0].decode() == f"{name} sha256:{fingerprint}"


def test_offline_flags_that_cannot_work_are_one_line_and_no_run_folder(store, tmp_path):
    path, runs = write_pickle(tmp_path / "data.pkl", d4rl_trajectories()), tmp_path / "runs"
    steps = sum(steps for steps, _ in EPISODES)
    for script in OFFLINE_SCRIPTS:
        result = run_in_process(
            script, "--dataset", path, *TINY_RUN, "--batch-size", "1000", "--runs-dir", str(runs),
            check=False,
        )  # fmt: skip
        assert_user_error(result, f"--batch-size 1000 is more than the dataset's {steps} trans")
        result = run_in_process(
            script, "--dataset", MINARI_ID, "--env-id", "Walker2d-v5", *TINY_RUN, check=False
        )
        assert_user_error(result, "was recorded in Hopper-v5, not in --env-id Walker2d-v5")
    assert not runs.exists()


def test_a_bc_model_reloads_with_alpha_0_and_says_what_it_ignores(tmp_path):
    path, runs = write_pickle(tmp_path / "data.pkl", d4rl_trajectories()), str(tmp_path / "runs")
    trained = run_in_process(
        "td3_bc.py", "--dataset", path, "--alpha", "0", "--total-updates", "4", "--save-model",
        *TINY_RUN, "--runs-dir", runs,
    )  # fmt: skip
    model = os.path.join(trained.summary["run_dir"], "agent.pt")
    result = run_in_process("td3_bc.py", "--load-model", model, *TINY_RUN, check=False)
    assert_user_error(result, f"cannot load {model}: it is a BC model: add --alpha 0")
    again = run_in_process(
        "td3_bc.py", "--load-model", model, "--alpha", "0", "--dataset", path, *TINY_RUN,
        "--runs-dir", runs,
    )  # fmt: skip
    assert "--dataset and --total-updates unread" in again.stdout
    assert again.summary["eval_mean_return"] == trained.summary["eval_mean_return"]


@pytest.mark.parametrize("script", ["td3_bc", "iql"])
def test_auto_precision_is_bf16_only_where_bf16_is_native(script, monkeypatch):
    module = __import__(script)
    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx2": True})
    assert module.resolve_precision("auto", cpu)[0] == "fp32"
    assert module.resolve_precision("bf16", cpu) == (
        "bf16", "--precision bf16; this CPU has no native bf16: slow"
    )  # fmt: skip
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": True})
    assert module.resolve_precision("auto", cpu) == (
        "bf16", "auto: this CPU has native bf16 (AVX512-BF16)"
    )  # fmt: skip
    assert module.resolve_precision("fp32", cpu) == ("fp32", "--precision fp32")


def test_bf16_keeps_the_outputs_in_fp32_and_the_run_says_its_precision(tmp_path):
    critic = td3_bc.TwinCritic(gym.spaces.Box(-1, 1, (11,)), gym.spaces.Box(-1, 1, (3,)), (8,))
    obs, actions = torch.randn(5, 11), torch.rand(5, 3)
    with torch.autocast("cpu", torch.bfloat16):
        q_values = critic(obs, actions)
    assert q_values.dtype == torch.float32 and q_values.shape == (2, 5)
    path = write_pickle(tmp_path / "data.pkl", d4rl_trajectories())
    result = run_in_process(
        "iql.py", "--dataset", path, "--total-updates", "4", "--precision", "bf16", *TINY_RUN,
        "--runs-dir", str(tmp_path / "runs"),
    )  # fmt: skip
    assert result.summary["precision"] == "bf16" and "precision bf16 (" in result.stdout


def test_subsample_dataset_keeps_every_nth_trajectory_whole_and_never_overwrites(tmp_path):
    trajectories = [trajectory for seed in range(3) for trajectory in d4rl_trajectories(seed)]
    source = write_pickle(tmp_path / "replay.pkl", trajectories)  # 9 trajectories
    tool = Path(__file__).resolve().parent.parent / "benchmarks" / "subsample_dataset.py"
    out = tmp_path / "replay-4th.pkl"
    run = [sys.executable, str(tool), source, "--every", "4", "--out", str(out)]
    result = subprocess.run(run, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    kept = envs.load_dataset(str(out))
    assert len(kept) == 3  # trajectories 0, 4 and 8
    for trajectory, original in zip(kept, trajectories[::4], strict=True):
        assert trajectory.keys() == original.keys()
        for key, values in original.items():
            np.testing.assert_array_equal(trajectory[key], values)
    steps = sum(len(trajectory["rewards"]) for trajectory in kept)
    assert f"3 trajectories, {steps} steps" in result.stdout
    assert f"sha256:{envs.dataset_fingerprint(kept)}" in result.stdout
    written = out.read_bytes()
    assert_user_error(subprocess.run(run, capture_output=True, text=True), "exists")
    assert out.read_bytes() == written and not (tmp_path / "replay-4th.pkl.partial").exists()
    run[4] = "0"
    assert_user_error(subprocess.run(run, capture_output=True, text=True), "--every")
