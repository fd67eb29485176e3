"""Learning curves of several implementations in one picture: IQM across seeds, 95% band.

eval_stats.py draws one --tag for every run it reads; this draws each input folder with a tag
of its own, so that this project's runs (`charts/episodic_return`, the return of each training
episode) and Stable-Baselines3's (`rollout/ep_rew_mean`, the mean of its last 100) share one
axis. An input is a folder of runs in any layout eval_stats.py finds (this project's and
CleanRL's `{env_id}__{exp_name}__{seed}__{time}`, SB3's `{tensorboard_log}/{tb_log_name}_{n}`),
optionally with `=TAG`. Every algorithm found is one curve: the IQM across its seeds on a
common grid of steps that every seed covers, with a 95% bootstrap band (eval_stats.py's
`learning_curves`); one seed, or seeds that share no steps, are drawn one by one. Runs of one
algorithm on different datasets (an offline run's text summary `dataset`) are curves of their
own, labelled with the dataset. An offline run's steps are updates, an online run's
environment steps: a picture has one x axis, so where the inputs hold both, the offline runs
are left out, in one printed line that names them and their algorithms. `--dataset` keeps
the offline runs of one dataset (its file's name or its fingerprint's first digits);
`--panels` draws each algorithm in a panel of its own, its tags side by side in one colour each
(a critic's `charts/q_estimate` beside `charts/q_true`, the same colours in every panel).

    python benchmarks/plot_learning_curves.py runs/hopper sb3_logs/Hopper-v5=rollout/ep_rew_mean \\
        --env-id Hopper-v5 --out docs/hopper_learning_curves.png
    python benchmarks/plot_learning_curves.py runs=charts/q_estimate runs=charts/q_true \\
        --dataset hopper-replay.pkl --panels --out critics.png
"""

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import eval_stats  # noqa: E402


@dataclass
class Args:
    inputs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="FOLDER[=TAG]")]
    """folders of runs, each optionally with the scalar to draw for its runs"""
    env_id: str = "Hopper-v5"
    """draw only the runs of this env"""
    tag: str = "charts/episodic_return"
    """the scalar drawn for inputs given without =TAG"""
    algorithms: tuple[str, ...] = ()
    """draw only these algorithms (exp names, SB3's tb_log_names; default: every one found)"""
    dataset: str | None = None
    """draw only the offline runs of this dataset (its file name, or its fingerprint's start)"""
    panels: bool = False
    """one panel per algorithm (in --algorithms' order), its tags in one colour each"""
    title: str | None = None
    """the picture's title (default: the env id and the budget)"""
    max_steps: int | None = None
    """draw only the points up to this step (env step, or update) (default: all of them)"""
    ylabel: str = "episode return"
    """the y axis's label"""
    xlabel: str | None = None
    """the x axis's label (default: "updates" for offline runs, else "environment steps")"""
    reference: Annotated[tuple[str, ...], tyro.conf.arg(metavar="NAME=VALUE ...")] = ()
    """horizontal reference lines, e.g. a dataset's mean episode return"""
    out: str = "learning_curves.png"
    """the PNG written"""
    seed: int = 1
    """seed of the bootstrap bands"""


def of_dataset(record, dataset: str) -> bool:
    """Whether an offline run's dataset record (name, fingerprint) is the one named."""
    return record is not None and (
        dataset in (record[0], eval_stats.basename(record[0])) or record[1].startswith(dataset)
    )


def curves_of(inputs, env_id, default_tag, algorithms, max_steps=None, dataset=None):
    """(algorithm, tag, dataset fingerprint or None) -> [(steps, values) per seed], the names
    of each fingerprint's dataset, and lines saying what was left out. `dataset`: only the
    runs of that dataset (others left out without a line: a filter, as `algorithms`)."""
    groups, names, notes = {}, {}, []
    for given in inputs:
        folder, _, tag = given.partition("=")
        tag = tag or default_tag
        if not Path(folder).is_dir():
            raise SystemExit(f"error: {folder} is not a folder")
        for run in eval_stats.find_runs([folder], Path(folder) / "_stats"):
            if run.reevaluation or run.env_id != eval_stats.task_id(env_id):
                continue
            if algorithms and run.algorithm not in algorithms:
                continue
            try:
                log = eval_stats.read_run(run.path, notes)
                scalars, record = log.scalars, eval_stats.dataset_record(log.texts)
            except (LookupError, eval_stats.CorruptEventFile, OSError) as error:
                notes.append(f"{run.path}: left out ({error})")
                continue
            if dataset is not None and not of_dataset(record, dataset):
                continue
            if tag not in scalars:
                notes.append(f"{run.path}: left out (no {tag} scalars)")
                continue
            steps, values = scalars[tag]
            if max_steps is not None:  # a long run drawn beside a short one: its first part
                kept = steps <= max_steps
                steps, values = steps[kept], values[kept]
                if not kept.any():
                    notes.append(f"{run.path}: left out (no {tag} point by step {max_steps:,})")
                    continue
            fingerprint = record and record[1]
            if record:
                names.setdefault(fingerprint, set()).add(record[0])
            groups.setdefault((run.algorithm, tag, fingerprint), []).append((steps, values))
    if not groups:
        of = f" of dataset {dataset}" if dataset is not None else ""
        raise SystemExit(
            f"error: no {env_id} runs{of} with the tags asked for in {', '.join(inputs)}"
        )
    return groups, names, notes


def one_axis(groups):
    """The groups one x axis can hold: all of them where they are all offline (updates) or all
    online (environment steps); else the online ones, and a line naming the offline ones."""
    offline = {key: curves for key, curves in groups.items() if key[2] is not None}
    if not offline or len(offline) == len(groups):
        return groups, None
    algorithms = sorted({key[0] for key in offline})
    line = (
        f"left out {sum(map(len, offline.values()))} offline runs ({', '.join(algorithms)}): "
        "their steps are updates, the others' environment steps, and a picture has one x axis; "
        "--algorithms " + " ".join(algorithms) + " draws them in one of their own"
    )
    return {key: curves for key, curves in groups.items() if key[2] is None}, line


def curve_labels(groups, names):
    """A legend label per group: the algorithm, with the tag where the algorithm is drawn with
    several, and the dataset where it learnt from several."""
    datasets = eval_stats.dataset_labels(names)
    labels = {}
    for algorithm, tag, fingerprint in groups:
        same = [key for key in groups if key[0] == algorithm]
        label = algorithm + (f" {tag}" if len({key[1] for key in same}) > 1 else "")
        if len({key[2] for key in same}) > 1:
            label += f" [{datasets.get(fingerprint, eval_stats.NO_DATASET)}]"
        labels[algorithm, tag, fingerprint] = label
    return labels


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__)
    if args.max_steps is not None and args.max_steps < 1:
        raise SystemExit("error: --max-steps must be at least 1")
    groups, names, notes = curves_of(
        args.inputs, args.env_id, args.tag, args.algorithms, args.max_steps, args.dataset
    )
    groups, left_out = one_axis(groups)
    offline = any(key[2] is not None for key in groups)
    unit = "updates" if offline else "steps"
    labels = curve_labels(groups, names)
    # a panel per algorithm (and dataset), or one for all; in a panel of its own an algorithm's
    # tags are told apart by colour, the same tag the same colour in every panel
    order = {name: i for i, name in enumerate(args.algorithms)}
    panel_keys = sorted(
        {(key[0], key[2]) for key in groups} if args.panels else {None},
        key=lambda panel: (order.get(panel[0], len(order)), panel[0]) if panel else 0,
    )
    colors = eval_stats.algorithm_colors(
        {key[1] for key in groups} if args.panels else labels.values()
    )
    figure, axes = eval_stats.new_figure(
        len(panel_keys), 7.5 if len(panel_keys) == 1 else 0.6 + 3.2 * len(panel_keys), 4.6
    )
    longest = 0
    for key, curves in groups.items():
        label, tag = labels[key], key[1]
        ax = axes[panel_keys.index((key[0], key[2]) if args.panels else None)]
        rng = eval_stats.rng_for(args.seed, "curve", args.env_id, label)
        (lines,) = eval_stats.learning_curves(curves, rng, tag == eval_stats.TRAIN_TAG, False)
        if len(curves) == 1:
            shown = "1 seed"
        elif len(lines) > 1:
            shown = f"{len(curves)} seeds one by one: no step all reach"
        else:
            shown = f"IQM of {len(curves)} seeds"
        color = colors[tag if args.panels else label]
        name = f"{tag} ({shown})" if args.panels else f"{label}, {tag} ({shown})"
        for i, line in enumerate(lines):
            eval_stats.draw_band(ax, *line, color, name if i == 0 else "_nolegend_")
        if args.panels:
            ax.set_title(label.replace(f" {tag}", ""), fontsize=9)
        last_step = max(int(steps[-1]) for steps, _ in curves)
        longest = max(longest, last_step)
        final = lines[0][1][-1] if len(lines) == 1 else None
        print(
            f"{label}: {tag}, {len(curves)} run{'s' * (len(curves) > 1)}, "
            f"{unit} up to {last_step:,}" + ("" if final is None else f", last point {final:.1f}")
        )
    for item in args.reference:
        name, _, value = item.rpartition("=")
        try:
            value = float(value)
        except ValueError:
            name = ""
        if not name:
            raise SystemExit(f"error: --reference {item!r}: expected NAME=VALUE")
        for ax in axes:
            ax.axhline(value, color="black", lw=0.8, ls=":")
            ax.annotate(name, (0, value), xycoords=("axes fraction", "data"), fontsize=7,
                        xytext=(3, 2), textcoords="offset points")  # fmt: skip
    for i, ax in enumerate(axes):
        ax.set_xlabel(
            args.xlabel or (eval_stats.UPDATES_AXIS if offline else eval_stats.STEPS_AXIS)
        )
        if i == 0:
            ax.set_ylabel(args.ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7 if len(axes) == 1 else 6, loc="lower right")
    figure.suptitle(
        args.title or f"{args.env_id}, {longest:,} {unit}: learning curves (bands: 95% CI)"
    )
    eval_stats.save(figure, Path(args.out))
    for note in notes + ([left_out] if left_out else []):
        print(f"note: {note}")
    print(f"wrote {args.out}")
