"""One J: training's final table, ``sacclf evaluate``, ``sacclf simulate``, the dashboard's reference
lines and the studies' rollouts give the same state cost J, total cost J_total and return on the
same policy and the same start states, under the same names (``sacclf_core.costs``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from _support import TINY

from app.learning import reference_costs
from sacclf_core import costs
from sacclf_core.cli import main
from sacclf_core.config import RunConfig
from sacclf_core.evaluation import policy_controller
from sacclf_core.studies.runs import traced_rollouts
from sacclf_core.training.evaluate import SHARED_EVAL_SEED, load_run

EPISODES = 3
KEYS = ("cost_J", "J_total", "return_")


def _rows(text: str) -> dict[str, str]:
    """The evaluation table's rows by controller (the printed line, numbers as printed)."""
    names = ("policy + filter", "policy alone", "saturated LQR", "filter alone")
    return {line[:16].strip(): line for line in text.splitlines() if line[:16].strip() in names}


def _simulate(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(["simulate", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)["results"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A tiny NCT run with policy selection, trained by ``sacclf train``, and what it printed."""
    run = tmp_path_factory.mktemp("costs") / "run"
    with pytest.MonkeyPatch.context() as mp:
        import io
        import sys

        out = io.StringIO()
        mp.setattr(sys, "stdout", out)
        rc = main(["train", "--env", "nct", "--steps", "240", "--out", str(run), "--quiet",
                   *[a for s in [*TINY, "env.horizon=60", f"eval_episodes={EPISODES}", "learn.select_every=120",
                                 "learn.select_episodes=2", "checkpoint_interval=0"] for a in ("--set", s)]])
    assert rc == 0
    return run, out.getvalue()


def test_train_evaluate_simulate_dashboard_and_studies_agree(trained: tuple[Path, str],
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    run, train_text = trained
    summary = json.loads((run / "summary.json").read_text())
    final = summary["evaluation"]
    assert summary["selection"]["step"] in (120, 240)  # the final policy is a selected one
    assert final["policy_filtered"]["episodes"] == EPISODES

    # sacclf evaluate: the run's eval_episodes by default, the same starts, the same numbers and table
    assert main(["evaluate", str(run)]) == 0
    eval_text = capsys.readouterr().out
    evaluated = json.loads((run / "evaluation.json").read_text())
    assert evaluated["episodes"] == EPISODES and evaluated["seed"] == SHARED_EVAL_SEED
    for name in ("policy_filtered", "policy_unfiltered", "lqr", "clf_qp"):
        for key in KEYS:
            assert evaluated["results"][name][key] == final[name][key], (name, key)
    assert _rows(eval_text) == _rows(train_text) and len(_rows(eval_text)) == 4
    sentence = costs.starts(EPISODES, SHARED_EVAL_SEED)
    assert f"final evaluation: mean over {sentence}" in train_text and f"evaluation: mean over {sentence}" in eval_text
    for text in (train_text, eval_text):
        assert all(line in text for line in costs.legend())
        assert re.search(r"controller\s+J\s+J_total\s+return\s+violations\s+slack\s+filter on", text)
    assert "final policy: the one of step" in train_text

    # sacclf simulate: the run's policy through its filter, and the baselines on the run's configuration
    for argv, name in ((["--run", str(run)], "policy_filtered"), (["--run", str(run), "--controller", "lqr"], "lqr"),
                       (["--run", str(run), "--controller", "clf-qp"], "clf_qp"),
                       (["--env", "nct", "--controller", "lqr", "--seconds", "3", "--episodes", str(EPISODES)], "lqr")):
        sim = _simulate(capsys, *argv)
        assert sim["episodes"] == EPISODES, argv
        # simulate steps the Python path, the run's evaluations the kernel (training/fast_eval.py): equal
        # to the actor's float32 rounding for the policy, to float64 rounding for the baselines
        rel = 1e-6 if name == "policy_filtered" else 1e-12
        for key in KEYS:
            assert sim[key] == pytest.approx(final[name][key], rel=rel), (argv, key)
        if name == "policy_filtered":
            policy = sim["per_episode"]

    # the dashboard's reference lines: NCT's curve is J_total, on the same starts
    refs = reference_costs(RunConfig.from_dict(summary["config"]))
    assert refs["seed"] == SHARED_EVAL_SEED and refs["episodes"] == EPISODES
    assert refs["lqr"] == final["lqr"]["J_total"] and refs["filter_alone"] == final["clf_qp"]["J_total"]

    # the studies' rollouts (what the committed summaries were computed with) on the checkpoint's policy
    loaded = load_run(run)
    config = RunConfig.from_dict(summary["config"])
    studied = traced_rollouts(policy_controller(loaded.model), config, episodes=EPISODES, use_filter=True,
                              mismatch=loaded.mismatch)
    for key in ("cost_J", "J_total"):  # the first episode starts from the trained filter in both: equal
        assert studied["per_episode"][key][0] == policy[key][0], key
        # the studies run the later episodes on the same environment, whose learned model goes on from the
        # episode before, the evaluations each on its own (in the kernel): equal to the actor's rounding
        assert studied["mean"][key] == pytest.approx(final["policy_filtered"][key], rel=1e-6), key


def test_simulate_prints_the_costs_by_their_names(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--env", "nct", "--controller", "optimal", "--episodes", "2", "--seconds", "1"]) == 0
    text = capsys.readouterr().out
    assert costs.starts(2, SHARED_EVAL_SEED) in text
    for _, name, definition in costs.COSTS:
        assert re.search(rf"^  {re.escape(name)}\s+= \S+\s+{re.escape(definition)}$", text, re.M), name
    assert "diverged: 0 of 2" in text


def test_total_cost_reads_j_total_or_minus_the_return() -> None:
    assert costs.total_cost({"J_total": 2.5, "return_": -9.0}) == 2.5
    assert costs.total_cost({"return_": -3.0}) == 3.0
    assert costs.total_cost({"J_total": None, "return_": -4.0}) == 4.0
    assert costs.total_cost({}) != costs.total_cost({})  # NaN
    assert costs.starts(1, 5) == "1 episode from the shared start states reset(seed=5 + i)"
