"""Ctrl-C in the middle of TensorBoard writes: how often it breaks the writer, plain and held.

Each try starts a process that writes scalars in a loop (the worst case: it is always
writing), sends it SIGINT after a random 0.05-0.3 s, and counts it broken when the process
does not close its writer and exit within 10 s: either the writer thread died
(`task_done() called too many times`) or the exit hung. "plain" raises KeyboardInterrupt
wherever the signal lands, as `signal.default_int_handler` does; "held" blocks SIGINT and
SIGTERM around each batch of 50 writes and the flush, as the scripts' `write_scalars` does.

    python benchmarks/bench_interrupt_tensorboard.py [--tries 80]
"""

import argparse
import random
import signal
import subprocess
import sys
import tempfile
import time

WRITER = """
import signal, sys, tempfile
from torch.utils.tensorboard import SummaryWriter
held = sys.argv[1] == "held"
signal.signal(signal.SIGINT, signal.default_int_handler)
writer = SummaryWriter(tempfile.mkdtemp())
print("ready", flush=True)
step = 0
try:
    while True:
        if held:
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        for _ in range(50):
            writer.add_scalar("x", 1.0, step)
            step += 1
        writer.flush()
        if held:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
except KeyboardInterrupt:
    pass
writer.close()
print("closed", flush=True)
"""


def broken(mode: str, rng: random.Random) -> bool:
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as file:
        file.write(WRITER)
    process = subprocess.Popen(
        [sys.executable, file.name, mode], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    process.stdout.readline()
    time.sleep(rng.uniform(0.05, 0.3))
    process.send_signal(signal.SIGINT)
    try:
        stdout, _ = process.communicate(timeout=10)
        return "closed" not in stdout
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
        return True


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=80, help="tries of each mode")
    tries = parser.parse_args().tries
    rng = random.Random(0)
    for mode in ("plain", "held"):
        failures = sum(broken(mode, rng) for _ in range(tries))
        print(f"{mode}: {failures} of {tries} interrupted writers broke or hung")
