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


def _time_to_quality():
    import importlib.util

    spec = importlib.util.spec_from_file_location("time_to_quality", bench.benchmarks_dir() / "time_to_quality.py")
    ttq = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ttq)
    return ttq


def _fake_result(spec: dict, times: list[float], Js: list[float]) -> dict:
    snaps = [{"step": 100 * (i + 1), "t": t, "J": J} for i, (t, J) in enumerate(zip(times, Js, strict=True))]
    return {"spec": spec, "key": spec["key"], "J_LQR": 0.5, "snapshots": snaps, "t_train_start": 4.0,
            "t_end": times[-1], "fast_update": False, "load_start": [1.0, 1.0, 1.0], "load_end": [1.0, 1.0, 1.0]}


def test_time_to_quality_page_is_written_from_the_stored_results_and_finished_runs_are_skipped(tmp_path,
                                                                                               capsys) -> None:
    import json

    ttq = _time_to_quality()
    argv = ["--quick", "--out", str(tmp_path / "out"), "--results", str(tmp_path / "ttq.md")]
    tasks = ttq.plan(ttq.parse(argv))
    assert [t["variant"] for t in tasks] == ["sacclf", "sacclf-sb3", "sb3"] * 2 + ["dashboard"]
    for t in tasks:
        path = ttq.result_path(tmp_path / "out", t)
        path.parent.mkdir(parents=True, exist_ok=True)
        if t["kind"] == "dashboard":
            res = {"spec": t, "key": t["key"], "below_lqr": {"step": 200, "value": 0.45, "t": 31.5}, "lqr_line": 0.5,
                   "below_filter_alone": {"step": 100, "t_after_run_seen": 12.0}, "steps_trained": 200,
                   "load_start": [1.0, 1.0, 1.0]}
        elif t["variant"] == "sb3":  # never within 1.2 J_LQR
            res = _fake_result(t, [5.0, 6.0, 7.0, 8.0], [9.0, 5.0, 2.0, 0.9])
        else:  # 1.2 J_LQR (0.6) at the third snapshot, J_LQR (0.5) at the fourth
            res = _fake_result(t, [10.0, 20.0, 30.0, 40.0], [1.0, 0.7, 0.55, 0.45])
        path.write_text(json.dumps(res))
    assert ttq.execute(tasks, tmp_path / "out") == (0, len(tasks), 0)  # all done: nothing runs
    assert ttq.main([*argv, "--render-only"]) == 0
    text = (tmp_path / "ttq.md").read_text()
    head = ("| variant | seeds | s to 1.2 J_LQR, median (range) | reached | steps to 1.2 J_LQR | s to 1.0 J_LQR, "
            "median (range) | reached | steps to 1.0 J_LQR | final J / J_LQR | s to the end of training "
            "| s before training |")
    assert text.count(head) == 2 and "## nct" in text and "## satellite" in text
    assert "| SAC-CLF, defaults (`sac.fast_update=false`) | 1 | 30.0 | 1/1 | 300 | 40.0 | 1/1 | 400 | 0.900 | 40 |" \
        in text
    assert "| stock SB3 SAC | 1 | never | 0/1 | never | never | 0/1 | never | 1.800 | 8 | 4.0 |" in text
    assert "the two SAC-CLF rows are the same configuration run twice" in text
    assert "| 0 | 200 | 31.5 | 0.45 / 0.5 | 100 | 1.0 |" in text  # the dashboard's demo
    assert "- satellite: to 1.2 J_LQR from the process's start" in text


@pytest.mark.slow
def test_time_to_quality_quick_runs_every_variant_end_to_end(tmp_path, capsys) -> None:
    out = tmp_path / "ttq.md"
    assert main(["bench", "time_to_quality", "--quick", "--out", str(tmp_path / "out"), "--results", str(out)]) == 0
    text = out.read_text()
    for system in ("nct", "satellite"):
        section = text.split(f"## {system}")[1].split("\n## ")[0]
        for row in ("| SAC-CLF, defaults", "| SAC-CLF, SB3's update | 1 |", "| stock SB3 SAC | 1 |"):
            assert row in section
    assert "## The dashboard's default demo" in text and "| seed | below LQR: step |" in text
    assert "No run has been stored yet" not in text and "1 failed" not in text
