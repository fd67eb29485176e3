"""Long runs stay flat: resident memory and event-file size of each script over its first minute.

Each script is started with a budget far beyond the minute (and, for one extra run, an
evaluation of 10^8 episodes after a short training), its resident memory read from
/proc/PID/status at 10 s and at 60 s, the size of its run folder at 60 s; then it gets a
Ctrl-C (SIGINT), which must end it with exit status 130 and its logs kept. Linux only (/proc).
The runs go one at a time, so each has a core of its own.

    python benchmarks/bench_long_runs.py [--seconds 60] [--scripts qlearning_tabular.py ...]
"""

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LONG = {
    "qlearning_tabular.py": ["--total-episodes", "1000000000"],
    "dqn.py": ["--total-timesteps", "1000000000"],
    "reinforce.py": ["--total-episodes", "1000000000"],
    "a2c.py": ["--total-episodes", "1000000000"],
    "ppo.py": ["--total-episodes", "1000000000"],
    # the evaluation, not the training, is what runs long here
    "a2c.py --eval-episodes 100000000": [
        "--total-episodes", "100", "--eval-episodes", "100000000",
    ],
}  # fmt: skip


def resident_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def folder_mb(folder: str) -> float:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file()) / 2**20


def measure(name: str, seconds: float) -> str:
    script, flags = name.split()[0], LONG[name]
    with tempfile.TemporaryDirectory() as runs:
        process = subprocess.Popen(
            [sys.executable, str(ROOT / script), *flags, "--runs-dir", runs],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        started = time.monotonic()
        time.sleep(10)
        at_10 = resident_mb(process.pid)
        time.sleep(seconds - 10)
        at_end, logged = resident_mb(process.pid), folder_mb(runs)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=120)
        lines = [line for line in out.splitlines() if line.startswith("[")]
        return (
            f"| `{name}` | {at_10:.0f} | {at_end:.0f} | {at_end - at_10:+.0f} | {logged:.1f} | "
            f"{len(lines)} | {process.returncode} | {time.monotonic() - started:.0f} |"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--scripts", nargs="+", default=list(LONG), choices=list(LONG))
    options = parser.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M')} on {os.cpu_count()} cores")
    print(
        f"| run | RSS at 10 s (MB) | RSS at {options.seconds:.0f} s (MB) | growth | "
        f"run folder at {options.seconds:.0f} s (MB) | progress lines | exit status | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in options.scripts:
        print(measure(name, options.seconds), flush=True)
