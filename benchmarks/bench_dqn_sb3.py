"""DQN on CartPole-v1: Stable-Baselines3 with rl-baselines3-zoo's settings beside dqn.py.

For each seed, one SB3 run and then one `dqn.py` run, one at a time on the same machine. Both
train at the same update ratio (a gradient step per two environment steps) and are judged by
the same code, `envs.evaluate` of `dqn.greedy_action`: every 10,000 environment steps (dqn.py:
at the first episode end past each), 10 greedy episodes from eval seed 10,000 + seed, outside
the training clock. The table gives, per run, the first step and the
training seconds at which that 10-episode greedy mean reached 475, and the final 100-episode
greedy mean (SB3: after its 50k-step budget; dqn.py: its own budget, below).

    pip install stable-baselines3==2.9.2   # SB3 is needed only here
    python benchmarks/bench_dqn_sb3.py [--seeds 0 1 2 3 4] [--runs-dir runs/dqn_sb3]
"""

import argparse
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import envs  # noqa: E402

from scripttools import read_scalars  # noqa: E402

from dqn import greedy_action  # noqa: E402

THRESHOLD, EVAL_INTERVAL, EVAL_EPISODES = 475.0, 10_000, 10
# rl-baselines3-zoo, hyperparams/dqn.yml, CartPole-v1: 128 gradient steps every 256 env steps
SB3_STEPS = 50_000
SB3_SETTINGS = dict(
    learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000, gamma=0.99,
    target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
    exploration_final_eps=0.04, policy_kwargs=dict(net_arch=[256, 256]),
)  # fmt: skip
# dqn.py with the zoo's settings at the same update ratio (128 gradient steps every 256 env
# steps; the target copied before each training, as SB3's every-10-steps copy amounts to),
# SB3's Huber loss and gradient clipping at 10, double DQN (dqn.py's default) and CleanRL's
# 120-84 MLP
DQN_FLAGS = (
    "--total-timesteps 50000 --learning-rate 2.3e-3 --batch-size 64 --buffer-size 100000 "
    "--learning-starts 1000 --gamma 0.99 --target-network-frequency 256 --train-frequency 256 "
    "--gradient-steps 128 --exploration-fraction 0.16 --end-e 0.04 --hidden-sizes 120 84 "
    "--loss huber --max-grad-norm 10"
)


def run_sb3(seed: int) -> tuple[list, float]:
    """Train SB3's DQN; return [(env step, train seconds, greedy mean)] and the final mean."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    eval_env = gym.make("CartPole-v1")

    class GreedyEvaluation(BaseCallback):
        def _on_training_start(self):
            self.started, self.eval_seconds, self.records = time.perf_counter(), 0.0, []

        def _on_step(self) -> bool:
            if self.num_timesteps % EVAL_INTERVAL == 0:
                paused = time.perf_counter()
                train_seconds = paused - self.started - self.eval_seconds
                evaluation = envs.evaluate(eval_env, act, EVAL_EPISODES, seed + 10_000)
                self.records.append((self.num_timesteps, train_seconds, evaluation["mean_return"]))
                self.eval_seconds += time.perf_counter() - paused
            return True

    model = DQN("MlpPolicy", "CartPole-v1", seed=seed, device="cpu", **SB3_SETTINGS)

    def act(obs):  # SB3's greedy action, through the same code as dqn.py's
        return greedy_action(model.q_net, obs, model.device)

    callback = GreedyEvaluation()
    model.learn(SB3_STEPS, callback=callback)
    return callback.records, envs.evaluate(eval_env, act, 100, seed + 10_000)["mean_return"]


def run_dqn(seed: int, runs_dir: Path) -> tuple[list, float]:
    """Run dqn.py with DQN_FLAGS; read the same records from its event file."""
    command = [sys.executable, str(ROOT / "dqn.py"), "--env-id", "CartPole-v1",
               "--seed", str(seed), *DQN_FLAGS.split(), "--eval-interval", str(EVAL_INTERVAL),
               "--interval-eval-episodes", str(EVAL_EPISODES), "--eval-episodes", "100",
               "--runs-dir", str(runs_dir)]  # fmt: skip
    finished = subprocess.run(command, capture_output=True, text=True, check=True)
    run_dir = finished.stdout.strip().splitlines()[-1].split("run_dir=")[1]
    scalars = read_scalars(run_dir)
    seconds = dict(scalars["charts/train_seconds"])
    records = [(step, seconds[step], value) for step, value in scalars["charts/greedy_return"]]
    return records, float(np.mean([v for _, v in scalars["eval/episodic_return"]]))


def first_reach(records: list) -> str:
    reached = [(step, seconds) for step, seconds, value in records if value >= THRESHOLD]
    return f"{reached[0][0]} | {reached[0][1]:.1f}" if reached else "never | -"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--runs-dir", default=str(ROOT / "runs" / "dqn_sb3"))
    options = parser.parse_args()
    torch.set_num_threads(1)  # as dqn.py: one thread per run
    print(f"dqn.py flags: {DQN_FLAGS}")
    rows = []
    for seed in options.seeds:
        for name, run in [("SB3 DQN (zoo)", run_sb3), ("dqn.py", run_dqn)]:
            records, final = run(seed) if run is run_sb3 else run(seed, Path(options.runs_dir))
            rows.append(f"| {name} | {seed} | {first_reach(records)} | {final:.1f} |")
            print(rows[-1], flush=True)
    print(
        f"\n| implementation | seed | first 10-episode greedy mean >= {THRESHOLD:.0f}: env steps "
        "| train seconds | final greedy mean (100 ep.) |"
    )
    print("|---|---|---|---|---|")
    print("\n".join(rows))
