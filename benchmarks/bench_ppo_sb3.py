"""ppo.py against Stable-Baselines3's PPO on CartPole-v1, same budget, same protocol, seeds 0-4.

SB3 runs with rl-baselines3-zoo's CartPole-v1 settings (8 envs, n_steps 32, batch 256, gamma
0.98, GAE lambda 0.8, 20 epochs, no entropy bonus, learning rate and clip range linear from
1e-3 and 0.2); ppo.py with the flags the README documents. Both get 100,000 environment steps
and one thread each, and run one after the other, seed by seed, so that both meet the same
machine at the same moment. Protocol: a 10-episode greedy evaluation (eval env seeded 10,000 +
seed) at the first update ending at or past every 10,000 steps; reported are the first such
check that averages >= 475 (its env steps and the training seconds so far, evaluations not
counted), the training seconds of the whole budget and a final 100-episode greedy mean.
ppo.py makes the same checks itself (`--eval-interval 10000`: environment steps) and logs them.

    python benchmarks/bench_ppo_sb3.py [--seeds 0 1 2 3 4] [--runs-dir runs/ppo_sb3]

Needs `pip install stable-baselines3==2.9.2` (requirements-dev.txt).
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from scripttools import parse_summary, read_scalars  # noqa: E402

BUDGET, CHECK_EVERY, THRESHOLD = 100_000, 10_000, 475.0
PPO_FLAGS = (
    "--env-id CartPole-v1 --num-envs 4 --episodes-per-batch 4 --learning-rate 3e-3 "
    "--entropy-coef 0 --update-epochs 10 --num-minibatches 4 "
    f"--total-episodes 100000 --total-timesteps {BUDGET} --eval-episodes 100 "
    f"--eval-interval {CHECK_EVERY}"
)


def first_solve(checks):
    """The first check at or past each multiple of CHECK_EVERY that reaches THRESHOLD.

    `checks`: (env steps, greedy mean, train seconds) in step order; None where none does.
    """
    for mark in range(CHECK_EVERY, BUDGET + 1, CHECK_EVERY):
        check = next((c for c in checks if c[0] >= mark), None)
        if check is not None and check[1] >= THRESHOLD:
            return check
    return None


def run_ppo(seed: int, runs_dir: Path) -> dict:
    command = [sys.executable, str(ROOT / "ppo.py"), *PPO_FLAGS.split(), "--seed", str(seed),
               "--runs-dir", str(runs_dir)]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, check=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))  # fmt: skip
    summary = parse_summary(result.stdout)
    scalars = read_scalars(summary["run_dir"])
    seconds = dict(scalars["charts/train_seconds"])
    checks = [(step, value, seconds[step]) for step, value in scalars["charts/greedy_return"]]
    return {"solve": first_solve(checks), "seconds": summary["train_seconds"],
            "final": summary["eval_mean_return"], "steps": int(summary["env_steps"])}  # fmt: skip


def greedy_mean(model, episodes: int, seed: int) -> float:
    """Mean return of `episodes` greedy episodes on 10 envs seeded from `seed`."""
    import gymnasium as gym

    envs = gym.make_vec("CartPole-v1", num_envs=min(episodes, 10))
    obs, _ = envs.reset(seed=seed)
    returns, running = [], np.zeros(envs.num_envs)
    fresh = np.ones(envs.num_envs, dtype=bool)  # next-step autoreset: skip the reset steps
    while len(returns) < episodes:
        actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, terminations, truncations, _ = envs.step(actions)
        running += rewards * fresh
        ended = (terminations | truncations) & fresh
        returns.extend(running[ended])
        running[ended] = 0.0
        fresh = ~(terminations | truncations)
    envs.close()
    return float(np.mean(returns[:episodes]))


def run_sb3(seed: int) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)

    class Checks(BaseCallback):
        """A greedy evaluation at the first update ending at or past each 10k steps."""

        def __init__(self):
            super().__init__()
            self.checks, self.eval_seconds, self.next_mark = [], 0.0, CHECK_EVERY

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:  # the previous update has just ended
            if self.num_timesteps >= self.next_mark:
                started = time.perf_counter()
                mean = greedy_mean(self.model, 10, 10_000 + seed)
                self.eval_seconds += time.perf_counter() - started
                train_seconds = time.perf_counter() - self.started - self.eval_seconds
                self.checks.append((self.num_timesteps, mean, train_seconds))
                self.next_mark += CHECK_EVERY

        def _on_training_start(self) -> None:
            self.started = time.perf_counter()

    def linear(start):
        return lambda progress_remaining: progress_remaining * start

    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98,
                n_epochs=20, ent_coef=0.0, learning_rate=linear(1e-3), clip_range=linear(0.2),
                seed=seed, device="cpu", verbose=0)  # fmt: skip
    checks = Checks()
    started = time.perf_counter()
    model.learn(total_timesteps=BUDGET, callback=checks)
    seconds = time.perf_counter() - started - checks.eval_seconds
    if model.num_timesteps >= checks.next_mark:  # the check after the last update
        checks._on_rollout_start()
    final = greedy_mean(model, 100, 10_000 + seed)
    return {"solve": first_solve(checks.checks), "seconds": seconds, "final": final,
            "steps": model.num_timesteps}  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--runs-dir", default=str(ROOT / "runs" / "ppo_sb3"))
    options = parser.parse_args()
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise SystemExit(
            "error: needs stable-baselines3: pip install stable-baselines3==2.9.2"
        ) from None
    print(f"ppo.py flags: {PPO_FLAGS}")
    rows = []
    for seed in options.seeds:
        for name, run in [("ppo.py", lambda s: run_ppo(s, Path(options.runs_dir))),
                          ("SB3 PPO (zoo)", run_sb3)]:  # fmt: skip
            result = run(seed)
            solve = result["solve"]
            first = f"{solve[0]} | {solve[2]:.1f}" if solve else "never | -"
            rows.append(f"| {name} | {seed} | {first} | {result['seconds']:.1f} | "
                        f"{result['steps']} | {result['final']:.1f} |")  # fmt: skip
            print(rows[-1], flush=True)
    print(f"\n{time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, one thread per run")
    print(f"| algorithm | seed | first 10-episode greedy mean >= {THRESHOLD:.0f}: env steps | "
          "train seconds so far | train seconds, whole budget | env steps | final greedy mean "
          "(100 ep.) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
