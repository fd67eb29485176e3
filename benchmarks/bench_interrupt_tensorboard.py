"""Ctrl-C in the middle of TensorBoard writes: where it is raised, how often it breaks the writer.

Each try starts a process that writes scalars in a loop (the worst case: it is always
writing), sends it SIGINT after a random 0.05-0.3 s, and records two things: whether the
KeyboardInterrupt was raised inside a batch of writes (50 `add_scalar` and a `flush`), and
whether the process broke, that is did not close its writer and exit within 10 s: either the
writer thread died (`task_done() called too many times`) or the exit hung. Three modes:
"plain" raises KeyboardInterrupt wherever the signal lands, as `signal.default_int_handler`
does; "signals_held" wraps each batch in `envs.signals_held()`, as the scripts' `write_scalars`
does; "pthread_sigmask" blocks SIGINT and SIGTERM around each batch instead, which torch's
import defeats (another thread takes the signal and Python raises it in this one all the same).

    python benchmarks/bench_interrupt_tensorboard.py [--tries 80]
"""

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODES = ("plain", "signals_held", "pthread_sigmask")
WRITER = """
import contextlib, signal, sys, tempfile
sys.path.insert(0, sys.argv[2])
import envs
from torch.utils.tensorboard import SummaryWriter

@contextlib.contextmanager
def masked():
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})

held = {"plain": contextlib.nullcontext, "signals_held": envs.signals_held,
        "pthread_sigmask": masked}[sys.argv[1]]
signal.signal(signal.SIGINT, signal.default_int_handler)
with tempfile.TemporaryDirectory() as log_dir:
    writer = SummaryWriter(log_dir)
    print("ready", flush=True)
    step, inside = 0, False
    try:
        while True:
            with held():
                inside = True
                for _ in range(50):
                    writer.add_scalar("x", 1.0, step)
                    step += 1
                writer.flush()
                inside = False
    except KeyboardInterrupt:
        print("inside" if inside else "between", flush=True)
    writer.close()
    print("closed", flush=True)
"""


def interrupt(script: str, mode: str, rng: random.Random) -> tuple[bool, bool]:
    """One try: (raised inside the writes, broke or hung)."""
    process = subprocess.Popen(
        [sys.executable, script, mode, ROOT],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    process.stdout.readline()  # "ready"
    time.sleep(rng.uniform(0.05, 0.3))
    process.send_signal(signal.SIGINT)
    try:
        stdout, _ = process.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        stdout, _ = process.communicate()
    return "inside" in stdout.split(), "closed" not in stdout.split()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=80, help="tries of each mode")
    tries = parser.parse_args().tries
    rng = random.Random(0)
    with tempfile.TemporaryDirectory() as folder:
        script = os.path.join(folder, "writer.py")
        with open(script, "w") as file:
            file.write(WRITER)
        for mode in MODES:
            results = [interrupt(script, mode, rng) for _ in range(tries)]
            inside, broken = (sum(column) for column in zip(*results, strict=True))
            print(
                f"{mode}: raised inside the writes in {inside} of {tries} tries, "
                f"broke or hung {broken} of {tries}"
            )
