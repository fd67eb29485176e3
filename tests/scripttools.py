"""Helpers for tests that run a script the way a user does: in a subprocess."""

import errno
import io
import os
import runpy
import signal
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parent.parent


def run_script(script: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run `python script args...` from the repository root; parse its `summary` line."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, str(ROOT / script), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    if check:
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
        result.summary = parse_summary(result.stdout)
    return result


def run_in_process(script: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run a script's main block in this process, as `python script args...` would.

    It saves the interpreter's start-up and the imports (torch alone takes seconds). An
    `error: ...` SystemExit becomes one line on stderr and exit status 1, as Python does; any
    other exception propagates and fails the test, as a traceback would fail a user.
    """
    stdout, stderr, argv = io.StringIO(), io.StringIO(), sys.argv
    sys.argv, returncode = [str(ROOT / script), *args], 0
    # the scripts install Ctrl-C and SIGTERM handlers of their own: give pytest its own back
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with redirect_stdout(stdout), redirect_stderr(stderr):
            runpy.run_path(str(ROOT / script), run_name="__main__")
    except SystemExit as exit_:
        if isinstance(exit_.code, str):
            stderr.write(exit_.code + "\n")
            returncode = 1
        else:
            returncode = exit_.code or 0
    finally:
        sys.argv = argv
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    result = subprocess.CompletedProcess(sys.argv, returncode, stdout.getvalue(), stderr.getvalue())
    if check:
        assert returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
        result.summary = parse_summary(result.stdout)
    return result


def run_tracked_in_process(
    script: str, *args: str, check: bool = True
) -> subprocess.CompletedProcess:
    """`run_in_process` for a `--track` run, then what W&B leaves in a process undone, as the
    end of the script's own process would drop it: its patch of TensorBoard's writer (which
    would send every later writer's events to W&B), its service and threads, and its hooks
    on sys.exit and sys.excepthook. W&B offline (WANDB_MODE=offline) or refused: no network."""
    import wandb

    hooks = sys.exit, sys.excepthook
    try:
        return run_in_process(script, *args, check=check)
    finally:
        wandb.tensorboard.unpatch()
        wandb.teardown()
        sys.exit, sys.excepthook = hooks


def parse_summary(stdout: str) -> dict:
    """The last printed line, `summary key=value ...`, as a dict of floats (run_dir a str)."""
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("summary "), f"last line is not a summary: {last!r}"
    pairs = dict(item.split("=", 1) for item in last.split()[1:])
    assert list(pairs)[-1] == "run_dir", "run_dir must come last"
    words = ("run_dir", "precision")  # the values that are no numbers
    return {k: v if k in words else float(v) for k, v in pairs.items()}


def read_scalars(run_dir: str) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of a run (size_guidance 0: no reservoir sampling), as (step, value)."""
    accumulator = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {
        tag: [(event.step, event.value) for event in accumulator.Scalars(tag)]
        for tag in accumulator.Tags()["scalars"]
    }


def assert_user_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    """A user mistake: non-zero exit, one line on stderr naming the problem, no traceback."""
    assert result.returncode != 0
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert "Traceback" not in result.stderr, result.stderr
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def interrupt_script(
    script: str, *args: str, sig=signal.SIGINT, wait_for: str = ""
) -> subprocess.CompletedProcess:
    """Start `python script args...`, send `sig` once it prints its first line (that starts
    with `wait_for`), and return what it printed and its exit status (a real process: signals
    need one)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    process = subprocess.Popen(
        [sys.executable, str(ROOT / script), *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    first_line = line = process.stdout.readline()
    while line and not line.startswith(wait_for):  # "" is the end: the script stopped itself
        line = process.stdout.readline()
        first_line += line
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=120)
    return subprocess.CompletedProcess(
        process.args, process.returncode, first_line + stdout, stderr
    )


def wandb_history(offline_run: str) -> dict[str, list[float]]:
    """Every history value of an offline W&B run, by key, read from its `.wandb` file: a
    LevelDB-style log (a 7-byte header, then 32 KiB blocks of records, each with a 7-byte
    header: CRC, length, type full/first/middle/last) of wandb's protobuf `Record`s."""
    import json
    import struct

    from wandb.proto import wandb_internal_pb2

    (path,) = Path(offline_run).glob("*.wandb")
    data, position, records, pending = path.read_bytes(), 7, [], b""
    while position + 7 <= len(data):
        if (left := 32768 - position % 32768) < 7:  # a block's tail too short for a header
            position += left
            continue
        _, length, kind = struct.unpack("<IHB", data[position : position + 7])
        chunk, position = data[position + 7 : position + 7 + length], position + 7 + length
        if kind == 0:
            break
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):
            records.append(pending)
    history = {}
    for raw in records:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(raw)
        for item in record.history.item if record.WhichOneof("record_type") == "history" else []:
            key = item.key or "/".join(item.nested_key)
            history.setdefault(key, []).append(json.loads(item.value_json))
    return history


def fill_disk_after(monkeypatch, free: int) -> None:
    """Make the disk full once `free` more bytes are written, as a small tmpfs does:
    TensorBoard's event-file writes (in its writer thread) are cut where the space ends and
    fail with ENOSPC, and so do the scripts' saves (at their fsync, as on NFS)."""
    from tensorboard.compat.tensorflow_stub.io import gfile

    write_events, fsync = gfile.LocalFileSystem._write, os.fsync
    left = [free]

    def use(size: int) -> int:
        room = min(size, left[0])
        left[0] -= room
        return room

    def events(self, filename, file_content, mode):
        room = use(len(file_content))
        write_events(self, filename, file_content[:room], mode)
        if room < len(file_content):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def sync(fd):
        if use(size := os.fstat(fd).st_size) < size:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        fsync(fd)

    monkeypatch.setattr(gfile.LocalFileSystem, "_write", events)
    monkeypatch.setattr(os, "fsync", sync)
