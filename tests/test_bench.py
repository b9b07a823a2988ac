"""``sacclf bench``: dispatch to the benchmark scripts; the filter benchmark runs end to end."""

from __future__ import annotations

import pytest

from sacclf_core.cli import main
from sacclf_core.commands import bench


def test_every_listed_benchmark_names_a_script_in_benchmarks_dir() -> None:
    assert bench.benchmarks_dir().name == "benchmarks"
    assert (bench.benchmarks_dir() / bench.BENCHMARKS["filter"]).is_file()


def test_missing_benchmarks_dir_is_a_clear_error(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(bench, "benchmarks_dir", lambda: tmp_path / "benchmarks")
    assert main(["bench", "filter"]) == 2
    err = capsys.readouterr().err
    assert "benchmark 'filter' needs" in err and "filter_bench.py, which does not exist" in err


def test_filter_benchmark_writes_its_table(tmp_path, capsys) -> None:
    out = tmp_path / "filter.md"
    # --slow-instances 0: ProxQP at its default max_iter can take ~50 s on one instance
    rc = main(["bench", "filter", "--instances", "1", "--exact-repeats", "1", "--filter-calls", "10",
               "--slow-instances", "0", "--batch-repeats", "1", "--out", str(out)])
    assert rc == 0
    text = out.read_text()
    calls = {"exact": 8, "proxsuite posed": 24, "proxsuite@1e8, max_iter 1000": 8, "osqp@1e8": 8, "clarabel@1e8": 8}
    for solver, n in calls.items():  # 8 cases x 1 instance, times the timed calls per instance
        assert f"| {solver} | {n} | " in text
    assert "| proxsuite@1e8 | 0 | - | - | - | not run |" in text
    assert "| exact | 8 | " in text and "0 (0.0 %) | 0 of 8 | 0 |" in text  # exact: no failures, its own reference
    assert "| satellite, continuous, 0 | 10 | " in text and "| nct, sampled, 1 | 1 | " in text  # compiled and python
    assert text.count("x |") >= 8  # the python / compiled ratio of each case
    assert "| satellite, sampled, 1 | " in text.split("## `CLFQPFilter.filter_batch`")[1]  # the batched table


def test_unknown_benchmark_is_refused(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["bench", "speed"])
    assert e.value.code == 2
    assert "invalid choice: 'speed'" in capsys.readouterr().err


def test_learning_bench_set_moves_every_row_and_leaves_rows_it_does_not_act_on_keyed_as_before(capsys) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("learning_bench", bench.benchmarks_dir() / "learning_bench.py")
    lb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lb)
    steps = {"nct": 600, "satellite": 600}
    names = ["ours", "plain SAC", "paper", "- proposal transition"]
    extra = {"c 10": ("learn.proposal_penalty=10",)}
    _, default = lb.plan([*names, "c 10"], 1, steps, extra, envs=("nct",))
    _, moved = lb.plan(names, 1, steps, {}, envs=("nct",), base=("learn.proposal_penalty=10",))
    assert moved[("nct", "ours")] == default[("nct", "c 10")] != default[("nct", "ours")]  # NCT's default is c = 5
    for inert in ("plain SAC", "paper", "- proposal transition"):  # no proposal transition priced: same run
        assert moved[("nct", inert)] == default[("nct", inert)]
    with pytest.raises(SystemExit):
        lb.main(["--envs", "nct", "--set", "learn.proposal_penalty=-1", "--render-only"])
    assert "--set: learn.proposal_penalty=-1: learn.proposal_penalty must be in [0, 1e+06]" in capsys.readouterr().err
