"""CartPole-v1 with a 100k-step budget: REINFORCE and A2C over seeds 0-4.

Runs `benchmark.py` with the per-env flags the README documents, plus a 10-episode greedy
evaluation at the first update at or past every 2,000 environment steps (`--eval-interval`
counts steps), then reads the run logs for the environment steps and training seconds at which
that greedy return first reached 475, beside the final 100-episode greedy evaluation.

    python benchmarks/bench_cartpole.py [--runs-dir runs/cartpole]
"""

import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from scripttools import read_scalars  # noqa: E402

FLAGS = (
    "--episodes-per-batch 4 --num-envs 4 --learning-rate 1e-2 --total-episodes 100000 "
    "--total-timesteps 100000 --eval-episodes 100 --eval-interval 2000"
)
THRESHOLD = 475.0

if __name__ == "__main__":
    given = sys.argv[sys.argv.index("--runs-dir") + 1] if "--runs-dir" in sys.argv else None
    runs_dir = Path(given or ROOT / "runs" / "cartpole").resolve()
    command = [sys.executable, str(ROOT / "benchmark.py"), "--env-ids", "CartPole-v1",
               "--scripts", "reinforce.py", "a2c.py", f"--extra-args={FLAGS}",
               "--runs-dir", str(runs_dir)]  # fmt: skip
    print("running:", " ".join(command[1:]))
    subprocess.run(command, check=False)

    print(
        f"\n| algorithm | seed | final greedy mean (100 ep.) | env steps | first 10-episode greedy "
        f"mean >= {THRESHOLD:.0f}: env steps | train seconds |"
    )
    print("|---|---|---|---|---|---|")
    for run_dir in sorted(p for p in runs_dir.iterdir() if p.name.startswith("CartPole-v1__")):
        _, algorithm, seed, _ = run_dir.name.split("__")
        scalars = read_scalars(run_dir)
        final = np.mean([v for _, v in scalars["eval/episodic_return"]])
        steps = scalars["charts/episodic_length"][-1][0]
        seconds = dict(scalars["charts/train_seconds"])
        reached = [step for step, value in scalars["charts/greedy_return"] if value >= THRESHOLD]
        first = f"{reached[0]} | {seconds[reached[0]]:.1f}" if reached else "never | -"
        print(f"| {algorithm} | {seed} | {final:.1f} | {steps} | {first} |")
