"""A smaller dataset of the same quality mix: every n-th trajectory of a logged dataset.

A replay log (`ppo_continuous_action.py --save-dataset` of a whole training run) holds its
trajectories in the order they were played, from a random policy to the trained one; every
n-th of them spans the same range of quality with a tenth of the steps, so that offline
scripts can be compared on data smaller and noisier than the one they were tuned on. The
trajectories are kept whole (every key, as read), the output is a pickle in D4RL's layout,
written whole or not at all, and an existing file is never overwritten.

    python benchmarks/subsample_dataset.py hopper-replay.pkl --every 10 --out hopper-replay-10th.pkl
"""

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402

from ppo_continuous_action import save_dataset  # noqa: E402  (--save-dataset's writer)


@dataclass
class Args:
    dataset: Annotated[str, tyro.conf.Positional]
    """the dataset to draw from: a pickle, or a Minari dataset (as the scripts' --dataset)"""
    out: str
    """the pickle to write (a new file)"""
    every: int = 10
    """keep trajectories 0, n, 2n, ... in the order the dataset holds them"""


def subsample(trajectories: list[dict], every: int) -> list[dict]:
    """Every `every`-th trajectory, from the first, whole and in order (each column an array,
    as D4RL's layout has it and as the writer sizes it)."""
    kept = trajectories[::every]
    return [{key: np.asarray(values) for key, values in trajectory.items()} for trajectory in kept]


def describe(trajectories: list[dict]) -> str:
    returns = envs.dataset_returns(trajectories)
    steps = sum(len(trajectory["rewards"]) for trajectory in trajectories)
    return (
        f"{len(trajectories)} trajectories, {steps:,} steps; return mean {returns.mean():.1f}, "
        f"median {np.median(returns):.1f}, best {returns.max():.1f}; "
        f"sha256:{envs.dataset_fingerprint(trajectories)}"
    )


def main(args: Args) -> None:
    if args.every < 1:
        raise SystemExit(f"error: --every must be >= 1, not {args.every}")
    if os.path.lexists(args.out):
        raise SystemExit(f"error: --out {args.out} exists; name a new file")
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise SystemExit(f"error: --out {args.out}: no such folder {folder}")
    trajectories = envs.load_dataset(args.dataset)
    kept = subsample(trajectories, args.every)
    save_dataset(kept, args.out)  # whole or not at all; a full disk is one error line
    print(f"from {args.dataset}: {describe(trajectories)}")
    print(f"every {args.every}-th trajectory, {args.out}: {describe(kept)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
