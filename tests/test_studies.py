"""The paper's studies: definitions, dedup, resume, determinism, and the quick profile end to end."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from sacclf_core.cli import main
from sacclf_core.errors import ConfigError
from sacclf_core.studies import run_studies, study_tasks
from sacclf_core.studies.analysis import TABLE_COLUMNS, binned_curve, eval_curve
from sacclf_core.studies.executor import load_summary
from sacclf_core.studies.runs import step_counts, training_trace
from sacclf_core.studies.spec import build_study, get_profile, resolve, run_key

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUICK = get_profile("quick")


# ----------------------------------------------------------------------------- definitions
def _spec(study: str, env: str, variant: str, seed: int = 0):
    st = build_study(study, 2)
    return next(r for r in st.runs if r.env == env and r.variant == variant and r.seed == seed)


def test_paper_tables_with_corrected_labels() -> None:
    """Table 1-3 values; 'adaptive' means omega_eta > 0 and 'dampened' means beta > 0 (decision 4)."""
    for env, strict, slight in (("nct", 0.1, 0.01), ("satellite", 0.3, 0.03)):
        for level, eta0 in (("strict", strict), ("slight", slight)):
            for kind, omega in (("constant", 0.0), ("adaptive", 0.01)):
                cfg = resolve(_spec("adaptive", env, f"{level}, {kind}"), QUICK)
                assert (cfg.filter.eta0, cfg.filter.omega_eta, cfg.filter.beta) == (eta0, omega, 0.0)
                assert cfg.filter.k_eps == 1e8
                assert cfg.env.bias != "none"
        assert resolve(_spec("smoothing", env, "with dampening"), QUICK).filter.beta == 1.0
        assert resolve(_spec("smoothing", env, "without dampening"), QUICK).filter.beta == 0.0
        assert resolve(_spec("clf-design", env, "unit CLF"), QUICK).clf.method == "unit"
        assert resolve(_spec("safety", env, "plain SAC"), QUICK).use_filter is False


def test_shared_configurations_have_one_key_and_seeds_differ() -> None:
    keys = {run_key(_spec(s, "nct", v), QUICK) for s, v in
            (("clf-design", "LQR CLF"), ("smoothing", "without dampening"), ("safety", "SAC-CLF (continuous)"))}
    assert len(keys) == 1
    assert run_key(_spec("clf-design", "nct", "LQR CLF", 0), QUICK) != run_key(
        _spec("clf-design", "nct", "LQR CLF", 1), QUICK)
    assert run_key(_spec("clf-design", "nct", "LQR CLF"), QUICK) != run_key(
        _spec("clf-design", "nct", "LQR CLF"), get_profile("paper"))


def test_bad_study_profile_and_workers_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"study must be one of .*'clf-design'.*got 'clf'"):
        run_studies(["clf"], "quick", out_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"profile must be one of .*got 'fast'"):
        run_studies(["safety"], "fast", out_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"workers must be an integer in \[1, 64\], got 0"):
        run_studies(["safety"], "quick", out_dir=tmp_path, workers=0)
    with pytest.raises(ConfigError, match=r"seeds must be an integer in \[1, 100\], got 0"):
        build_study("safety", 0)


def test_cli_rejects_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["study", "safety", "--workers", "0"])
    assert e.value.code == 2
    assert "must be an integer in [1, 64], got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["study", "everything"])


# ----------------------------------------------------------------------------- analysis
def _fake(steps: list[int], costs: list[float]) -> dict:
    return {"train": {"step": steps, "cost_J": costs}, "evals": {"step": steps, "cost_J": costs}}


def test_curves_average_over_seeds_per_step_bin() -> None:
    a = _fake([100, 200, 300, 400], [4.0, 3.0, 2.0, 1.0])
    b = _fake([100, 200, 300, 400], [6.0, 5.0, 4.0, 3.0])
    c = binned_curve([a, b], "cost_J", total_steps=400, bins=2)
    np.testing.assert_allclose(c.mean, [4.5, 2.5])  # bin 1: (3.5 + 5.5) / 2, bin 2: (1.5 + 3.5) / 2
    np.testing.assert_allclose(c.std, [1.0, 1.0])
    e = eval_curve([a, b])
    np.testing.assert_allclose(e.step, [100, 200, 300, 400])
    np.testing.assert_allclose(e.mean, [5.0, 4.0, 3.0, 2.0])


def test_step_counts_are_exact_for_the_first_1000_steps(tmp_path: Path) -> None:
    path = tmp_path / "steps.jsonl"
    with open(path, "w") as f:
        for s in range(1, 1501):
            f.write(json.dumps({"step": s, "violated": s % 4 == 0 or s > 1000, "slack": 0.5 if s == 3 else 0.0,
                                "V": 1.0, "V_next": 1.1 if s % 5 == 0 else 0.9}) + "\n")
    c = step_counts(path)
    assert (c["early_steps"], c["early_violations"], c["early_slack_steps"]) == (1000, 250, 1)
    assert (c["steps"], c["violations"]) == (1500, 750)
    assert (c["early_rose"], c["rose"]) == (200, 300)
    assert not c["decimated"]
    assert c["cumulative"]["step"][-1] == 1500 and c["cumulative"]["violations"][-1] == 750


def test_training_trace_is_the_whole_episode_around_a_step(tmp_path: Path) -> None:
    path = tmp_path / "steps.jsonl"
    with open(path, "w") as f:
        for s in range(1, 31):  # episodes of 10 steps: 0 (steps 1-10), 1 (11-20), 2 (21-30)
            f.write(json.dumps({"step": s, "episode": (s - 1) // 10, "t": 0.05 * ((s - 1) % 10 + 1),
                                "u_rl": [float(s)], "u": [float(-s)]}) + "\n")
    tr = training_trace(path, 15)
    assert tr["episode"] == 1 and [u[0] for u in tr["u"]] == [-float(s) for s in range(11, 21)]
    assert len(tr["t"]) == 10 and tr["t"][0] == pytest.approx(0.05)


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def quick_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("studies")
    results = run_studies(["all"], "quick", out_dir=out, workers=2)
    return out, results


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_quick_profile_writes_figures_and_tables(quick_out: tuple[Path, dict]) -> None:
    out, results = quick_out
    import matplotlib.image as mpimg

    expected_figures = {"clf-design": 1, "adaptive": 1, "smoothing": 3, "safety": 3}
    for name, res in results.items():
        assert res.missing == 0
        assert len(res.figures) == expected_figures[name]
        for fig in res.figures:
            data = fig.read_bytes()
            assert data[:8] == PNG_MAGIC
            img = mpimg.imread(fig)
            assert img.shape[0] > 200 and img.shape[1] > 300
            assert float(np.std(img[..., :3])) > 0.01  # not a blank canvas
        study = build_study(name, QUICK.seeds)
        rows = _read_csv(out / name / f"{name}_table.csv")
        assert list(rows[0]) == list(TABLE_COLUMNS)
        assert [(r["env"], r["variant"]) for r in rows] == [(e, v) for e, vs in study.variants.items() for v in vs]
        for r in rows:
            trained = int(r["train_steps"]) > 0
            must = ["J_mean", "J_std", "viol_final", "slack_sum_final", "smoothness", "eta_min", "eta_max"]
            if trained:
                must += ["viol_first_1000", "viol_train", "slack_rate_train", "wall_s"]
            for col in must:
                assert math.isfinite(float(r[col])), (name, r["variant"], col, r[col])
            if r["env"] == "nct":
                assert float(r["J_ratio_mean"]) > 0.5  # J_total / V*(x0): V* bounds every policy's cost
        md = (out / name / f"{name}_table.md").read_text()
        assert all(v in md for vs in study.variants.values() for v in vs)


def test_safety_study_measures_what_it_claims(quick_out: tuple[Path, dict]) -> None:
    out, results = quick_out
    rows = {(r["env"], r["variant"]): r for r in results["safety"].rows}
    for env in ("nct", "satellite"):
        sac, plain = rows[(env, "SAC-CLF (continuous)")], rows[(env, "plain SAC")]
        steps = QUICK.total_steps[env]
        # every training step counted, from the first one (the window is shorter than 1,000 here)
        for (e, v), run_keys in _keys(out, "safety").items():
            if e != env or v not in ("SAC-CLF (continuous)", "plain SAC"):
                continue
            for k in run_keys:
                c = load_summary(out, k)["counts"]
                assert c["steps"] == steps and c["early_steps"] == min(steps, 1000) and not c["decimated"]
        assert 0.0 <= sac["viol_first_1000"] <= 1.0 and 0.0 <= plain["viol_first_1000"] <= 1.0
        # the untrained baselines are the same controllers on the same start states as every run
        assert rows[(env, "LQR")]["J_mean"] < rows[(env, "CLF-QP (zero ref.)")]["J_mean"]
    assert rows[("nct", "LQR")]["J_ratio_mean"] == pytest.approx(1.0, abs=0.5)


def _keys(out: Path, name: str) -> dict:
    _, keys = study_tasks(build_study(name, QUICK.seeds), QUICK)
    return keys


def test_finished_runs_are_skipped_and_an_interrupted_run_repeats_identically(quick_out: tuple[Path, dict]) -> None:
    out, _ = quick_out
    key = _keys(out, "clf-design")[("nct", "unit CLF")][0]
    before = load_summary(out, key)
    (out / "summaries" / f"{key}.json").unlink()  # as if the study had been stopped during this run
    assert (out / "runs" / key).is_dir()
    calls = []
    results = run_studies(["clf-design"], "quick", out_dir=out, workers=1,
                          progress=lambda done, total, task, o: calls.append((task.key, o.status)))
    assert calls == [(key, "done")]  # only the missing run ran; the other three were skipped
    after = load_summary(out, key)
    assert after["final"]["per_episode"]["cost_J"] == before["final"]["per_episode"]["cost_J"]
    assert after["train"]["cost_J"] == before["train"]["cost_J"]
    assert after["counts"]["violations"] == before["counts"]["violations"]
    assert results["clf-design"].missing == 0


def test_render_only_redraws_from_summaries(quick_out: tuple[Path, dict], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = quick_out
    copy = tmp_path / "copy"
    shutil.copytree(out / "summaries", copy / "summaries")  # the committed part of a study
    assert main(["study", "smoothing", "--profile", "quick", "--out", str(copy), "--render-only"]) == 0
    assert (copy / "smoothing" / "smoothing_traces.png").read_bytes()[:8] == PNG_MAGIC
    assert "smoothing: 4 table rows, 3 figures" in capsys.readouterr().out
    empty = tmp_path / "empty"
    assert main(["study", "smoothing", "--profile", "quick", "--out", str(empty), "--render-only"]) == 1
