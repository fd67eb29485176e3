"""benchmarks/bench_offline.py: a tiny run prints its table, and its FLOP counts are torch's."""

import importlib.util

import pytest
from scripttools import ROOT, run_in_process

SCRIPT = "benchmarks/bench_offline.py"


def load_benchmark():
    spec = importlib.util.spec_from_file_location("bench_offline", ROOT / SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tiny_run_prints_the_table():
    result = run_in_process(SCRIPT, "--rounds", "2", "--updates", "4", "--warmup-updates", "2",
                            check=False)  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    for row in (
        "| TD3+BC | ours fp32 |",
        "| TD3+BC | baseline",
        "| IQL | ours fp32 |",
        "| IQL | baseline",
    ):
        assert row in result.stdout
    assert "matmul floor" in result.stdout and "load average at start" in result.stdout


@pytest.mark.parametrize("algorithm", ["td3_bc", "iql"])
def test_flop_count_is_torchs(algorithm):
    # The hand count against torch's FlopCounterMode over two of our updates (TD3+BC: one with
    # the actor's step, one without).
    from torch.utils.flop_counter import FlopCounterMode

    bench = load_benchmark()
    run = bench.ours(algorithm, bench.make_data(0), 0)
    run(1)
    with FlopCounterMode(display=False) as counter:
        run(2)
    expected = bench.td3_bc_flops() if algorithm == "td3_bc" else bench.iql_flops()
    assert counter.get_total_flops() == 2 * expected
