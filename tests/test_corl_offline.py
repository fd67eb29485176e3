"""benchmarks/corl_offline.py: a CORL-shaped file runs through its own train() on exactly our
transitions, writes its evaluations and a score row eval_stats pools with our runs, leaves no
stand-in behind; the old-API env seeds as gym 0.23 did; bad input is one error line."""

import importlib.util
import pickle
import sys
import typing

import envs

import numpy as np
import pytest
from scripttools import ROOT, assert_user_error, run_in_process

import eval_stats

SCRIPT = "benchmarks/corl_offline.py"

# The shape of CORL's offline files (algorithms/offline/td3_bc.py): its imports, a TrainConfig
# dataclass, ReplayBuffer.sample, a trainer with .train(batch) and .total_it, wrap_env,
# eval_actor(env, actor, device, n_episodes, seed) and a pyrallis-wrapped train(config).
FAKE_CORL = """
from dataclasses import dataclass
from typing import Optional

import d4rl
import gym
import numpy as np
import pyrallis
import torch
import wandb

SEEN = {}


@dataclass
class TrainConfig:
    env: str = "hopper-medium-replay-v2"
    seed: int = 0
    max_timesteps: int = 1
    eval_freq: int = 1
    n_episodes: int = 1
    batch_size: int = 1
    tau: float = 0.0
    device: str = "cuda"
    checkpoints_path: Optional[str] = "somewhere"


class ReplayBuffer:
    def __init__(self, data):
        self.data = data

    def sample(self, batch_size):
        rows = np.random.randint(0, len(self.data["rewards"]), batch_size)
        return [torch.tensor(self.data["observations"][rows])]


class Actor(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(11, 3)

    def act(self, state, device):
        return torch.tanh(self.layer(torch.tensor(state, dtype=torch.float32))).detach().numpy()


class TD3_BC:
    def __init__(self, actor):
        self.actor, self.total_it = actor, 0

    def train(self, batch):
        self.total_it += 1
        return {}


def wrap_env(env, state_mean, state_std):
    return gym.wrappers.TransformObservation(env, lambda s: (s - state_mean) / state_std)


def eval_actor(env, actor, device, n_episodes, seed):
    env.seed(seed)
    returns = []
    for _ in range(n_episodes):
        state, done, total = env.reset(), False, 0.0
        while not done:
            state, reward, done, _ = env.step(actor.act(state, device))
            total += reward
        returns.append(total)
    return np.asarray(returns)


@pyrallis.wrap()
def train(config: TrainConfig):
    env = gym.make(config.env)
    dataset = d4rl.qlearning_dataset(env)
    SEEN.update(dataset=dataset, config=config)
    mean, std = dataset["observations"].mean(0), dataset["observations"].std(0) + 1e-3
    env = wrap_env(env, mean, std)
    env.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)
    buffer, trainer = ReplayBuffer(dataset), TD3_BC(Actor())
    wandb.init()
    for t in range(config.max_timesteps):
        trainer.train(buffer.sample(config.batch_size))
        if (t + 1) % config.eval_freq == 0:
            eval_actor(env, trainer.actor, config.device, config.n_episodes, config.seed)
"""
FAKE_YAML = "env: hopper-medium-replay-v2\nbatch_size: 4\ntau: 5e-3\n"


def load_harness():
    spec = importlib.util.spec_from_file_location("corl_offline", ROOT / SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fake_checkout(root):
    source = root / "algorithms" / "offline" / "td3_bc.py"
    source.parent.mkdir(parents=True)
    source.write_text(FAKE_CORL)
    config = root / "configs" / "offline" / "td3_bc" / "hopper" / "medium_replay_v2.yaml"
    config.parent.mkdir(parents=True)
    config.write_text(FAKE_YAML)
    return source


def hopper_trajectories():
    """Two short trajectories in D4RL's layout, one cut by a time limit, without
    next_observations (so the cut one's last step has no next state and is left out)."""
    rng = np.random.default_rng(0)
    return [
        {
            "observations": rng.normal(size=(steps, 11)),
            "actions": rng.uniform(-1, 1, (steps, 3)),
            "rewards": rng.normal(size=steps),
            "terminals": np.arange(steps) == steps - 1 if terminated else np.zeros(steps, bool),
        }
        for steps, terminated in ((7, True), (5, False))
    ]


def test_corl_runs_on_our_transitions_and_leaves_a_score_row_eval_stats_pools(
    tmp_path, monkeypatch, capsys
):
    harness = load_harness()
    source = fake_checkout(tmp_path / "CORL")
    monkeypatch.setitem(harness.CORL_BLOBS, "td3_bc", harness.git_blob(source))
    loaded = {}
    real_load = harness.load_corl
    monkeypatch.setattr(harness, "load_corl", lambda *a: loaded.setdefault("m", real_load(*a)))
    trajectories = hopper_trajectories()
    dataset = tmp_path / "mixed.pkl"
    dataset.write_bytes(pickle.dumps(trajectories))
    gym_before = sys.modules.get("gym")
    args = harness.Args(
        "td3_bc",
        corl=str(tmp_path / "CORL"),
        dataset=str(dataset),
        out=str(tmp_path / "run"),
        seed=3,
        total_updates=6,
        eval_interval=3,
        interval_eval_episodes=2,
        eval_episodes=4,
    )
    harness.main(args)

    seen = loaded["m"].SEEN
    ours = envs.transitions(hopper_trajectories())
    assert len(ours["rewards"]) == 11  # 7 + 5 - the cut trajectory's last step
    for theirs, key in (("observations", "obs"), ("next_observations", "next_obs"),
                        ("actions", "actions"), ("rewards", "rewards"),
                        ("terminals", "terminations")):  # fmt: skip
        np.testing.assert_array_equal(seen["dataset"][theirs], ours[key])
    config = seen["config"]  # the yaml's values, cast; the flags' in place of CORL's own
    assert (config.batch_size, config.tau, config.seed, config.max_timesteps) == (4, 0.005, 3, 6)
    assert (config.eval_freq, config.n_episodes, config.device) == (3, 2, "cpu")
    assert config.checkpoints_path is None
    assert sys.modules.get("gym") is gym_before and "d4rl" not in sys.modules

    rows = (tmp_path / "run" / "evals.csv").read_text().splitlines()
    assert rows[0] == "update,mean_return,normalized_score,episodes,kind"
    assert [row.split(",")[0::3] for row in rows[1:]] == [
        ["3", "2"], ["6", "2"], ["6", "4"]
    ]  # fmt: skip
    assert [row.split(",")[-1] for row in rows[1:]] == ["interval", "interval", "final"]
    (run,) = eval_stats.read_score_table(tmp_path / "run" / "score.csv", None, None)
    assert (run.env_id, run.algorithm, run.seed) == ("Hopper-v5", "corl_td3_bc", 3)
    assert run.fingerprint == envs.dataset_fingerprint(trajectories)
    final = float(rows[-1].split(",")[1])
    assert run.score == pytest.approx(final) and np.isfinite(final)
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith(f"summary eval_mean_return={final:.4f} ") and "updates=6" in summary

    with pytest.raises(SystemExit, match="exists"):  # a run never overwrites another
        harness.main(args)


def test_a_diverged_run_is_scored_as_a_random_policy_and_marked(tmp_path):
    harness = load_harness()
    args = harness.Args("iql", corl="CORL", dataset="mixed.pkl", out="run", seed=2)
    table = tmp_path / "score.csv"
    table.write_text(harness.score_table(args, float("nan"), "0123456789abcdef", 1.0))
    (run,) = eval_stats.read_score_table(table, None, None)
    assert run.diverged and run.score == pytest.approx(-20.272305)  # D4RL's random hopper
    assert (run.algorithm, run.seed, run.fingerprint) == ("corl_iql", 2, "0123456789abcdef")


def test_the_old_api_env_seeds_its_next_reset_as_gym_0_23_did():
    env = load_harness().OldApiEnv("Hopper-v5")
    env.seed(5)
    first, second = env.reset(), env.reset()
    env.seed(5)
    assert np.array_equal(env.reset(), first) and not np.array_equal(first, second)
    obs, reward, done, info = env.step(np.zeros(3, np.float32))
    assert obs.shape == (11,) and isinstance(reward, float) and done is False
    assert env.get_normalized_score(-20.272305) == pytest.approx(0.0)
    assert env.get_normalized_score(3234.3) == pytest.approx(1.0)


def test_yaml_values_are_cast_by_their_fields_type_as_pyrallis_does():
    decode = load_harness().decode
    assert decode("3e-4", float) == 3e-4 and decode(2, float) == 2.0
    optional_str = typing.Optional[str]  # noqa: UP045 (CORL's TrainConfig writes it so)
    assert decode(None, optional_str) is None and decode(10, int | None) == 10
    with pytest.raises(ValueError):
        decode("true", bool)


def test_bad_input_is_one_error_line_and_no_run_folder(tmp_path):
    fake_checkout(tmp_path / "CORL")
    dataset = tmp_path / "mixed.pkl"
    dataset.write_bytes(pickle.dumps(hopper_trajectories()))
    out = tmp_path / "run"
    good = ["td3_bc", "--corl", str(tmp_path / "CORL"), "--dataset", str(dataset)]
    for flags, message in (
        (["--out", str(out)], "is not CORL's file at eeeeef2"),
        (["--out", str(out), "--corl", str(tmp_path / "nowhere")], "no file"),
        (["--out", str(out), "--total-updates", "0"], "--total-updates"),
        (["--out", str(out), "--seed", "-1"], "--seed"),
        (["--out", str(out), "--env-id", "CartPole-v1"], "no references"),
        (["--out", str(tmp_path)], "exists"),
    ):
        assert_user_error(run_in_process(SCRIPT, *good, *flags, check=False), message)
        assert not out.exists()
