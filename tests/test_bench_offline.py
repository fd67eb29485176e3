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
    # CQL's blocks a tenth of --updates, at least 1, its warm-up shortened alike (rounded up)
    result = run_in_process(SCRIPT, "--rounds", "2", "--updates", "4", "--warmup-updates", "2",
                            check=False)  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    for row in (
        "| TD3+BC | ours fp32 |",
        "| TD3+BC | baseline",
        "| IQL | ours fp32 |",
        "| IQL | baseline",
        "| CQL | ours fp32 |",
        "| CQL | baseline",
    ):
        assert row in result.stdout
    assert "TD3+BC and IQL 4 updates (after 2 untimed); CQL 1 update (after 1 untimed)" in (
        result.stdout
    )
    assert "matmul floor" in result.stdout and "load average at start" in result.stdout


@pytest.mark.parametrize("algorithm", ["td3_bc", "iql", "cql"])
def test_flop_count_is_torchs(algorithm):
    # The hand count against torch's FlopCounterMode over two of our updates (TD3+BC: one with
    # the actor's step, one without).
    from torch.utils.flop_counter import FlopCounterMode

    bench = load_benchmark()
    if algorithm == "cql":  # the benchmark's CQL shapes are cql.py's defaults (CORL's hopper)
        args = bench.cql.Args()
        assert (args.hidden_sizes, args.cql_n_actions) == (bench.CQL_HIDDEN, bench.CQL_N_ACTIONS)
        assert round(bench.cql_flops() / 1e9, 2) == 13.49  # cql.py's count, above cql_update
    run = bench.ours(algorithm, bench.make_data(0), 0)
    run(1)
    with FlopCounterMode(display=False) as counter:
        run(2)
    expected = bench.FLOPS[algorithm]()
    assert counter.get_total_flops() == 2 * expected


def test_compiled_update_is_the_update():
    # --compile's update through torch.compile, traced by dynamo but run without inductor
    # (backend "eager": no C++ compiler, seconds not minutes): IQL's update draws no random
    # numbers, so its networks are the eager update's bit for bit. (TD3+BC's target noise comes
    # from another stream once compiled: the same algorithm, other numbers.)
    import torch

    bench = load_benchmark()
    data = bench.make_data(0)
    eager, traced = bench.ours("iql", data, 0), bench.ours("iql", data, 0, "fp32", "eager")
    torch._dynamo.utils.counters.clear()
    eager(3)
    traced(3)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > 0  # dynamo did trace it
    untrained = bench.ours("iql", data, 0).agent.parameters()
    after = list(traced.agent.parameters())
    assert not any(torch.equal(a, b) for a, b in zip(untrained, after, strict=True))  # trained
    for a, b in zip(eager.agent.parameters(), after, strict=True):
        assert torch.equal(a, b)


def test_compile_without_a_compiler_is_one_error(monkeypatch):
    from torch._inductor import cpp_builder, exc

    def no_compiler():
        raise exc.InvalidCxxCompiler

    monkeypatch.setattr(cpp_builder, "get_cpp_compiler", no_compiler)
    result = run_in_process(SCRIPT, "--compile", check=False)
    assert result.returncode == 2
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .endswith("error: --compile: inductor finds no C++ compiler (g++) on this machine")
    )
    assert "Traceback" not in result.stderr
