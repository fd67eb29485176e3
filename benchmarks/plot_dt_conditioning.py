"""A Decision Transformer's return against the target return it was conditioned on.

Reads the conditioning sweeps of run folders (`sweep/return_mean` at step = the target, as
`decision_transformer_eval.py --closed-loop --target-return A B C ...` and
`decision_transformer_train.py` log them), one line per run, or takes recorded figures as
`--points TARGET=RETURN ...`; the diagonal marks "returned what it was asked for".

    python benchmarks/plot_dt_conditioning.py runs/ --out docs/dt_conditioning.png
    python benchmarks/plot_dt_conditioning.py --points 3600=2399.1 1800=1714.1 450=411.8 \\
        --label "seed 1's model" --reference "dataset median episode=1045.2"
"""

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import eval_stats  # noqa: E402

SWEEP_TAG = "sweep/return_mean"


@dataclass
class Args:
    inputs: Annotated[
        tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="FOLDER ...")
    ] = ()
    """folders searched for run folders that logged a conditioning sweep"""
    points: Annotated[tuple[str, ...], tyro.conf.arg(metavar="TARGET=RETURN ...")] = ()
    """recorded figures to draw as one more line"""
    label: str = "recorded figures"
    """the legend entry of --points"""
    reference: Annotated[tuple[str, ...], tyro.conf.arg(metavar="NAME=RETURN ...")] = ()
    """horizontal reference lines, e.g. the dataset's median episode"""
    title: str = "Hopper-v5: Decision Transformer, return against target return"
    """the picture's title"""
    out: str = "dt_conditioning.png"
    """the PNG written"""


def pairs(items: tuple[str, ...], flag: str) -> list[tuple[str, float]]:
    """NAME=NUMBER items as (name, number); one error line for anything else."""
    parsed = []
    for item in items:
        name, sep, number = item.rpartition("=")
        try:
            parsed.append((name, float(number)))
        except ValueError:
            sep = ""
        if not sep or not name:
            raise SystemExit(f"error: {flag} {item!r}: expected NAME=NUMBER")
    return parsed


def sweeps_of(inputs: tuple[str, ...]) -> tuple[dict[str, tuple], list[str]]:
    """Run folder name -> (targets, mean returns) of every run below inputs with a sweep."""
    sweeps, notes = {}, []
    for run in eval_stats.find_runs(list(inputs), Path(inputs[0]) / "_stats"):
        try:
            scalars = eval_stats.read_run_scalars(run.path, notes)
        except (LookupError, eval_stats.CorruptEventFile, OSError) as error:
            notes.append(f"{run.path}: left out ({error})")
            continue
        if SWEEP_TAG not in scalars:
            notes.append(f"{run.path}: left out (no {SWEEP_TAG}: no closed-loop sweep)")
            continue
        sweeps[run.path.name] = scalars[SWEEP_TAG]
    return sweeps, notes


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__)
    lines, notes = sweeps_of(args.inputs) if args.inputs else ({}, [])
    if args.points:
        recorded = pairs(args.points, "--points")
        lines[args.label] = tuple(
            np.array(v) for v in zip(*((float(t), r) for t, r in recorded), strict=True)
        )
    references = pairs(args.reference, "--reference")
    if not lines:
        raise SystemExit("error: nothing to draw: no run folder with a sweep, and no --points")
    figure, (ax,) = eval_stats.new_figure(1, 6.5, 5.0)
    colors = eval_stats.algorithm_colors(lines)
    top = max(max(targets.max(), returns.max()) for targets, returns in lines.values())
    ax.plot([0, top * 1.05], [0, top * 1.05], color="grey", ls="--", lw=1, label="return = target")
    for name, (targets, returns) in lines.items():
        order = np.argsort(targets)
        ax.plot(targets[order], returns[order], marker="o", color=colors[name], label=name)
        print(
            name
            + ": "
            + ", ".join(
                f"{t:g} -> {r:.1f}" for t, r in zip(targets[order], returns[order], strict=True)
            )
        )
    for name, value in references:
        ax.axhline(value, color="black", lw=0.8, ls=":")
        ax.annotate(name, (0, value), xytext=(4, 3), textcoords="offset points", fontsize=8)
    ax.set_xlabel("target return (conditioning)")
    ax.set_ylabel("mean episode return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    figure.suptitle(args.title)
    eval_stats.save(figure, Path(args.out))
    for note in notes:
        print(f"note: {note}")
    print(f"wrote {args.out}")
