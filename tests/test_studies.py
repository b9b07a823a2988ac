"""The paper's studies: definitions, dedup, resume, determinism, and the quick profile end to end."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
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
from sacclf_core.studies.spec import (
    CONFIGS,
    FAST_OMEGA,
    MAIN_CONFIGS,
    PAPER_OMEGA,
    STUDY_NAMES,
    build_study,
    get_profile,
    resolve,
    run_key,
)
from sacclf_core.studies.tasks import unique_tasks

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUICK = get_profile("quick")


# ----------------------------------------------------------------------------- definitions
def _spec(study: str, env: str, variant: str, seed: int = 0):
    st = build_study(study, 2)
    return next(r for r in st.runs if r.env == env and r.variant == variant and r.seed == seed)


def test_paper_tables_with_corrected_labels() -> None:
    """Table 1-3 values; 'adaptive' means omega_eta > 0 and 'dampened' means beta > 0 (decision 4)."""
    for config in CONFIGS:
        for env, strict, slight in (("nct", 0.1, 0.01), ("satellite", 0.3, 0.03)):
            for level, eta0 in (("strict", strict), ("slight", slight)):
                for kind, omega in (("constant", 0.0), ("omega_eta=0.01", 0.01), ("omega_eta=1", 1.0)):
                    cfg = resolve(_spec("adaptive", env, f"{level}, {kind} ({config})"), QUICK)
                    assert (cfg.filter.eta0, cfg.filter.omega_eta, cfg.filter.beta) == (eta0, omega, 0.0)
                    assert cfg.filter.k_eps == 1e8
                    assert cfg.env.bias != "none"
                    assert cfg.filter.model == ("learned" if config == "ours" else "nominal")
            if config not in MAIN_CONFIGS:
                continue
            assert resolve(_spec("smoothing", env, f"with dampening ({config})"), QUICK).filter.beta == 1.0
            assert resolve(_spec("smoothing", env, f"without dampening ({config})"), QUICK).filter.beta == 0.0
            assert resolve(_spec("clf-design", env, f"unit CLF ({config})"), QUICK).clf.method == "unit"
        assert resolve(_spec("safety", "nct", "plain SAC (ours)"), QUICK).use_filter is False


def test_the_two_configurations_are_the_paper_preset_and_our_defaults() -> None:
    """paper: RunConfig.preset('paper') (continuous condition, its SAC); ours: for_env (sampled, improvements);
    both with SB3's own update, which the committed results were produced with."""
    from sacclf_core.config import RunConfig

    prof = get_profile("paper")
    sb3 = ["sac.fast_update=false"]
    for env in ("nct", "satellite"):
        paper = resolve(_spec("clf-design", env, "LQR CLF (paper)"), prof)
        ours = resolve(_spec("clf-design", env, "LQR CLF (ours)"), prof)
        want_paper = RunConfig.preset("paper", env).with_overrides(sb3)
        want_ours = RunConfig.for_env(env).with_overrides(sb3)
        assert paper.filter.condition == "continuous" and ours.filter.condition == "sampled"
        assert (paper.sac, paper.learn, paper.store_action) == (want_paper.sac, want_paper.learn,
                                                                  want_paper.store_action)
        assert (ours.sac, ours.learn, ours.store_action) == (want_ours.sac, want_ours.learn, want_ours.store_action)
        assert ours.learn.select_every > 0 and paper.learn.select_every == 0
        plain = resolve(_spec("safety", env, "plain SAC (ours)"), prof)
        assert plain.use_filter is False and plain.learn == want_ours.learn  # same improvements, no filter


def test_shared_configurations_have_one_key_and_seeds_differ() -> None:
    for config in MAIN_CONFIGS:
        keys = {run_key(_spec(s, "nct", f"{v} ({config})"), QUICK) for s, v in
                (("clf-design", "LQR CLF"), ("smoothing", "without dampening"), ("safety", "SAC-CLF"))}
        assert len(keys) == 1
    assert run_key(_spec("clf-design", "nct", "LQR CLF (ours)"), QUICK) != run_key(
        _spec("clf-design", "nct", "LQR CLF (paper)"), QUICK)
    assert run_key(_spec("clf-design", "nct", "LQR CLF (ours)", 0), QUICK) != run_key(
        _spec("clf-design", "nct", "LQR CLF (ours)", 1), QUICK)
    assert run_key(_spec("clf-design", "nct", "LQR CLF (ours)"), QUICK) != run_key(
        _spec("clf-design", "nct", "LQR CLF (ours)"), get_profile("paper"))


def test_paper_profile_plans_five_seeds_of_every_variant_in_both_configurations_once() -> None:
    prof = get_profile("paper")
    assert prof.seeds == 5
    every: list = []
    for name in STUDY_NAMES:
        study = build_study(name, prof.seeds)
        tasks, keys = study_tasks(study, prof)
        every += tasks
        trained = {(r.env, r.variant) for r in study.runs}
        for env, label in trained:
            assert len(keys[(env, label)]) == 5 and len(set(keys[(env, label)])) == 5, (name, env, label)
        roles = {(r.env, r.config, r.role) for r in study.runs}
        for env in ("nct", "satellite"):
            for role in {ro for e, _, ro in roles if e == env and ro != "plain SAC"}:
                want = CONFIGS if name == "adaptive" else MAIN_CONFIGS  # adaptive: the nominal model too
                assert {(env, c, role) for c in want} <= roles, (name, role)
    adaptive = build_study("adaptive", 5)
    omegas = {(r.config, resolve(r, prof).filter.omega_eta) for r in adaptive.runs}
    assert omegas == {(c, w) for c in CONFIGS for w in (0.0, PAPER_OMEGA, FAST_OMEGA)}
    # shared runs (LQR CLF = without dampening = SAC-CLF, per configuration) are planned once
    train = [t for t in unique_tasks(every) if t.kind == "train"]
    per_env = {"clf-design": 4, "adaptive": 18, "smoothing": 2, "safety": 1}  # distinct beyond the shared ones
    assert len(train) == 5 * 2 * sum(per_env.values())
    assert len({t.key for t in train}) == len(train)


def test_bad_study_profile_and_workers_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"study must be one of .*'clf-design'.*got 'clf'"):
        run_studies(["clf"], "quick", out_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"profile must be one of .*got 'fast'"):
        run_studies(["safety"], "fast", out_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"workers must be an integer in \[1, 64\], got 0"):
        run_studies(["safety"], "quick", out_dir=tmp_path, workers=0)
    with pytest.raises(ConfigError, match=r"seeds must be an integer in \[1, 100\], got 0"):
        build_study("safety", 0)
    spec = _spec("safety", "nct", "SAC-CLF (ours)")
    with pytest.raises(ConfigError, match=r"config must be one of 'paper', 'ours', 'nominal', got 'theirs'"):
        resolve(dataclasses.replace(spec, config="theirs"), QUICK)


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

    expected_figures = {"clf-design": 2, "adaptive": 3, "smoothing": 4, "safety": 4}  # curves per configuration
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
        sac, plain = rows[(env, "SAC-CLF (paper)")], rows[(env, "plain SAC (ours)")]
        steps = QUICK.total_steps[env]
        # every training step counted, from the first one (the window is shorter than 1,000 here)
        for (e, v), run_keys in _keys(out, "safety").items():
            if e != env or v not in ("SAC-CLF (paper)", "SAC-CLF (ours)", "plain SAC (ours)"):
                continue
            for k in run_keys:
                c = load_summary(out, k)["counts"]
                assert c["steps"] == steps and c["early_steps"] == min(steps, 1000) and not c["decimated"]
        assert 0.0 <= sac["viol_first_1000"] <= 1.0 and 0.0 <= plain["viol_first_1000"] <= 1.0
        # the untrained baselines are the same controllers on the same start states as every run
        assert rows[(env, "LQR")]["J_mean"] < rows[(env, "CLF-QP (zero ref.) (paper)")]["J_mean"]
    assert rows[("nct", "LQR")]["J_ratio_mean"] == pytest.approx(1.0, abs=0.5)


def _keys(out: Path, name: str) -> dict:
    _, keys = study_tasks(build_study(name, QUICK.seeds), QUICK)
    return keys


def test_finished_runs_are_skipped_and_an_interrupted_run_repeats_identically(quick_out: tuple[Path, dict]) -> None:
    out, _ = quick_out
    key = _keys(out, "clf-design")[("nct", "unit CLF (ours)")][0]
    before = load_summary(out, key)
    (out / "summaries" / f"{key}.json").unlink()  # as if the study had been stopped during this run
    assert (out / "runs" / key).is_dir()
    calls = []
    results = run_studies(["clf-design"], "quick", out_dir=out, workers=1,
                          progress=lambda done, total, task, o: calls.append((task.key, o.status)))
    assert calls == [(key, "done")]  # only the missing run ran; the other seven were skipped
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
    assert "smoothing: 8 table rows, 4 figures" in capsys.readouterr().out
    empty = tmp_path / "empty"
    assert main(["study", "smoothing", "--profile", "quick", "--out", str(empty), "--render-only"]) == 1


def test_a_redraw_keeps_the_manifest_and_describes_the_runs_workers(quick_out: tuple[Path, dict],
                                                                   tmp_path: Path) -> None:
    out, _ = quick_out
    copy = tmp_path / "copy"
    shutil.copytree(out / "summaries", copy / "summaries")
    manifest = {"invocations": [{"time_utc": "2026-01-01T01:00:00Z", "workers": 2, "ran": True, "done": 3,
                                 "wall_time_s": 600.0}]}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    page = tmp_path / "RESULTS.md"
    page.write_text(PAGE)
    # the references named, not found relative to the working directory (the command's default), so
    # that the test does not depend on where pytest is started
    assert main(["study", "safety", "--profile", "quick", "--out", str(copy), "--page", str(page),
                 "--references", str(REFERENCES), "--render-only"]) == 0
    assert json.loads((copy / "manifest.json").read_text()) == manifest
    text = page.read_text()
    assert f"--workers 2 --out {copy.as_posix()}" in text and "on 2 quiet workers" in text
    assert "(2026-01-01 00:50-01:00 UTC, 2 worker(s))" in text


# ----------------------------------------------------------------------------- the results page
PAGE = "# Results\n\nbefore\n\n<!-- studies:begin -->\nold block\n<!-- studies:end -->\n\n## After\nkept\n"
REFERENCES = Path(__file__).resolve().parent.parent / "benchmarks" / "results" / "learning" / "summaries"


def absolute_paths(text: str, *dirs: Path) -> list[str]:
    """The absolute paths ``text`` cites: link targets and code spans that start with "/", and
    any of ``dirs`` (as given and resolved) written out."""
    found = re.findall(r"\]\((/[^)]*)\)", text) + re.findall(r"`(/[^`\s]*)`", text)
    # a directory written out from its root: not the tail of a relative path ("../../check/x"
    # holds "/check/x" too, which failed a clone checked out at /check/...)
    return found + [str(p) for d in dirs for p in {d, d.resolve()}
                    if re.search(rf"(?<![\w.]){re.escape(str(p))}", text)]


def test_the_page_cites_relative_paths_wherever_the_checkout_is(tmp_path: Path) -> None:
    """The budget section names its references relative to the page, also when the checkout lies
    in a directory whose name begins with "tmp" (``mktemp -d``), beside the page's temporary one."""
    from sacclf_core.studies.page import budget_lines

    prof = get_profile("paper")
    tasks, _ = study_tasks(build_study("safety", 1, ("nct",)), prof)
    refs = tmp_path / "tmp.checkout" / "benchmarks" / "summaries"
    refs.mkdir(parents=True)
    cfg = resolve(_spec("safety", "nct", "SAC-CLF (ours)"), prof).to_dict()
    (refs / "0.json").write_text(json.dumps({"kind": "train", "config": cfg, "task_wall_time_s": 10.0,
                                             "evals": {"step": [], "cost_J": []}}))
    page_dir = tmp_path / "pytest-of-someone" / "test_page0" / "docs"
    page_dir.mkdir(parents=True)
    text = "\n".join(budget_lines(unique_tasks(tasks), prof, [refs], page_dir, workers=2))
    assert "`../../../tmp.checkout/benchmarks/summaries`" in text  # the old check saw "/tmp" here
    assert not absolute_paths(text, tmp_path, refs)
    assert absolute_paths(f"see [x]({refs}/0.json)", tmp_path) == [f"{refs}/0.json", str(tmp_path)]
    # a checkout at /check/work/main, cited from /tmp: the relative path's tail is no absolute path
    assert not absolute_paths("`../../../../check/work/main/benchmarks`", Path("/check/work/main/benchmarks"))
    assert absolute_paths("see /check/work/main/benchmarks", Path("/check/work/main/benchmarks"))


def test_page_is_written_from_the_quick_summaries(quick_out: tuple[Path, dict], tmp_path: Path) -> None:
    from sacclf_core.studies.page import headline_rows
    from sacclf_core.studies.verdicts import NOT_REPRODUCED, PARTLY, REPRODUCED

    out, _ = quick_out
    page = tmp_path / "docs" / "RESULTS.md"
    page.parent.mkdir()
    page.write_text(PAGE)
    results = run_studies(["all"], "quick", out_dir=out, run=False, page=page, references=[REFERENCES])
    text = page.read_text()
    assert text.startswith("# Results\n\nbefore\n\n<!-- studies:begin") and text.endswith("## After\nkept\n")
    assert "old block" not in text
    block = text[text.index("<!-- studies:begin"):text.index("<!-- studies:end -->")]
    # every figure the studies drew is linked, relative to the page, and exists
    for res in results.values():
        for fig in res.figures:
            rel = Path(os.path.relpath(fig, page.parent)).as_posix()
            assert f"]({rel})" in block and (page.parent / rel).is_file()
    # the headline: three controllers on both systems, numbers from the summaries themselves
    heads = headline_rows(results, QUICK)
    assert {(h["env"], h["controller"]) for h in heads} == {
        (e, c) for e in ("nct", "satellite") for c in ("SAC-CLF (paper)", "SAC-CLF (ours)", "plain SAC (ours)")}
    keys = _keys(out, "safety")
    for h in heads:
        sums = [load_summary(out, k) for k in keys[(h["env"], h["controller"])]]
        rate = sums[0]["counts"]["violations"] / sums[0]["counts"]["steps"]
        assert h["viol"][0] == pytest.approx(rate)
        assert f"| {h['env']} | {h['controller']} | 1 |" in block
    # one verdict per claim and configuration, each with its rule
    lines = [ln for ln in block.splitlines() if ln.startswith("| ") and "| **" in ln]
    claims: dict[str, set[str]] = {}
    for ln in lines:
        cells = [c.strip() for c in ln.strip("|").split(" | ")]
        assert cells[2].strip("*") in (REPRODUCED, PARTLY, NOT_REPRODUCED)
        assert cells[4].startswith("reproduced:")
        claims.setdefault(cells[0], set()).add(cells[1])
    assert len(claims) == 12  # clf design 2, adaptive 2 rates x 2 systems, smoothing 2, safety 2 x 2
    assert all(v == set(CONFIGS if c.startswith("Adaptive") else MAIN_CONFIGS) for c, v in claims.items())
    # the budget estimate counts the planned runs after sharing; every seed finished
    assert "Estimate: 50 training runs" in block
    assert "**Status: complete.** 50 distinct training runs" in block
    assert "Seeds finished per trained variant: `clf-design` 1 of 1; `adaptive` 1 of 1;" in block
    # links relative to the page, and no absolute path, wherever the checkout and the temporary
    # directory are (a substring test for "/tmp" failed when the checkout's directory name began
    # with "tmp": the relative path to the references then reads "../../tmp...")
    assert "../" in block and not absolute_paths(block, tmp_path, out, REFERENCES)
    # the smoothing verdicts' context: how much the final policy's proposals and commands vary
    from sacclf_core.studies.page import trace_variation
    smooth = _keys(out, "smoothing")
    (p_with, u_with, _), (p_without, _, _) = (
        trace_variation(load_summary(out, smooth[("nct", f"{role} (ours)")][0])) for role in ("with dampening",
                                                                                           "without dampening"))
    assert f"the proposals' mean abs(du) {p_with:.3g} with vs {p_without:.3g} without, the commands' {u_with:.3g}" \
        in block
    # the adaptive verdicts' context: how often the filter moved the final commands, from the summaries
    from sacclf_core.studies.page import intervention_rate
    from sacclf_core.studies.spec import FAST_OMEGA, adaptive_role, variant_label
    adaptive = _keys(out, "adaptive")
    labels = [variant_label(adaptive_role("strict", w), "ours") for w in (FAST_OMEGA, 0.0)]
    moved = [intervention_rate(load_summary(out, adaptive[("nct", label)][0])) for label in labels]
    assert (f"final commands moved by the CLF constraint {100 * moved[0]:.0f} % (adaptive) vs "
            f"{100 * moved[1]:.0f} % (constant)") in block


def test_trace_variation_is_the_step_to_step_change_of_proposals_and_commands() -> None:
    from sacclf_core.studies.page import trace_variation

    trace = {"u_rl": [[0.0, 0.0], [1.0, 2.0], [1.0, 2.0]], "u": [[0.0, 0.0], [0.5, 1.0], [1.0, 2.0]]}
    assert trace_variation({"trace": trace}) == pytest.approx((0.75, 0.75, 1 / 3))
    assert trace_variation({}) is None and trace_variation({"trace": {"u": [[1.0]], "u_rl": [[1.0]]}}) is None


def test_page_without_a_block_is_refused_before_any_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    page = tmp_path / "R.md"
    page.write_text("# no block here\n")
    with pytest.raises(ConfigError, match=r"page .*R.md' has no '<!-- studies:begin"):
        run_studies(["safety"], "quick", out_dir=tmp_path / "out", page=page)
    assert not (tmp_path / "out").exists()  # refused before anything ran
    assert main(["study", "safety", "--out", str(tmp_path / "o"), "--page", str(tmp_path / "missing.md"),
                 "--render-only"]) == 2
    assert "page must be an existing Markdown file" in capsys.readouterr().err
    assert main(["study", "safety", "--out", str(tmp_path / "o"), "--references", str(tmp_path / "nope"),
                 "--render-only"]) == 2
    assert "--references must be a directory of summaries" in capsys.readouterr().err


def test_reference_curves_are_those_of_runs_that_learn_alike() -> None:
    """A reference counts for a configuration's curve when only its seed, budget, bookkeeping or
    policy selection differ, also when its summary leaves a late field out at its neutral value."""
    from sacclf_core.config import key_view
    from sacclf_core.studies import budget

    cfg = resolve(_spec("clf-design", "nct", "LQR CLF (ours)"), get_profile("paper")).to_dict()
    unselected = {**cfg, "learn": {**cfg["learn"], "select_every": 0}}
    ref = {"config": key_view({**unselected, "seed": 9, "total_steps": 800}),
           "evals": {"step": [400, 800], "cost_J": [2.0, 1.0]}}
    other = {"config": {**cfg, "sac": {**cfg["sac"], "tau": 0.02}}, "evals": {"step": [400], "cost_J": [5.0]}}
    assert "select_every" not in ref["config"]["learn"]
    assert budget.curve_at(cfg, [ref, other], [400, 800, 1600])[0] == 1
    assert budget.curve_at(cfg, [ref, other], [400, 800, 1600])[1][:2] == [2.0, 1.0]
    assert budget.curve_at(other["config"], [ref, other], [400])[1] == [5.0]
    # the paper's configuration stores the applied action: its proposal penalty acts on nothing, and a
    # reference run at another penalty (NCT's default changed from 10 to 5) learns alike
    paper = resolve(_spec("clf-design", "nct", "LQR CLF (paper)"), get_profile("paper")).to_dict()
    assert paper["learn"]["proposal_penalty"] == 5.0
    old = {"config": {**paper, "learn": {**paper["learn"], "proposal_penalty": 10.0}},
           "evals": {"step": [400], "cost_J": [7.0]}}
    assert budget.curve_at(paper, [old], [400]) == (1, [7.0])
    # without the filter-aware update no network sees the condition: its constraint input is inert too
    hidden = {**old, "config": {**old["config"], "learn": {**old["config"]["learn"], "constraint_input": False}}}
    assert budget.curve_at(paper, [hidden], [400]) == (1, [7.0])
    assert budget.curve_at(cfg, [{**old, "config": {**cfg, "learn": {**cfg["learn"], "proposal_penalty": 10.0}}}],
                           [400])[0] == 0  # ours prices the proposal transition: another run


def test_budget_estimate_uses_the_quietest_matching_reference() -> None:
    from types import SimpleNamespace

    from sacclf_core.studies import budget

    prof = get_profile("paper")
    cfg = resolve(_spec("clf-design", "nct", "LQR CLF (ours)"), prof).to_dict()
    paper = resolve(_spec("clf-design", "nct", "LQR CLF (paper)"), prof).to_dict()
    refs = [{"kind": "train", "config": {**cfg, "total_steps": 1000}, "task_wall_time_s": t} for t in (30.0, 10.0)]
    refs.append({"kind": "train", "config": {**paper, "total_steps": 1000}, "task_wall_time_s": 2.0})
    ref = budget.match(cfg, refs)
    assert (ref.ms_per_step, ref.runs, ref.dropped) == (10.0, 2, ())
    tasks = [SimpleNamespace(kind="train", config=c, order=(i,)) for i, c in enumerate([cfg, cfg, paper])]
    est = budget.estimate(tasks, refs, workers=2)
    steps = prof.total_steps["nct"]
    assert est["worker_s"] == pytest.approx((10.0 + 10.0 + 2.0) * steps / 1000)
    assert est["wall_s"] == pytest.approx(12.0 * steps / 1000)  # the third run joins the first free worker
    assert budget.makespan([3.0, 1.0, 1.0, 1.0], 2) == 3.0
    plain = {**cfg, "use_filter": False}
    weak = budget.match(plain, refs)  # no plain SAC reference: matched on the system only, and it says so
    assert weak.dropped[0] == "use_filter" and "filter.condition" in weak.dropped and weak.ms_per_step == 2.0


def test_budget_section_names_the_curves_that_are_not_flat_at_the_budget(tmp_path: Path) -> None:
    from sacclf_core.studies.page import budget_lines

    prof = get_profile("paper")
    tasks, _ = study_tasks(build_study("safety", 1, ("nct",)), prof)
    refs = tmp_path / "refs"
    refs.mkdir()
    budget_steps = prof.total_steps["nct"]
    curves = {"SAC-CLF (paper)": [8.0, 4.0], "SAC-CLF (ours)": [0.8, 0.78], "plain SAC (ours)": [3.0, 3.1]}
    for i, (label, js) in enumerate(curves.items()):
        cfg = resolve(_spec("safety", "nct", label), prof).with_overrides(["total_steps=10000"]).to_dict()
        (refs / f"{i}.json").write_text(json.dumps({
            "kind": "train", "config": cfg, "task_wall_time_s": 100.0 * (i + 1),
            "evals": {"step": [budget_steps, 10_000], "cost_J": js}}))
    text = "\n".join(budget_lines(unique_tasks(tasks), prof, [refs], tmp_path, workers=2))
    flagged = text.split("are not flat")[0].rsplit("the curves of", 1)[1]
    assert "paper on nct (8 -> 4)" in flagged
    assert "ours on nct" not in flagged and "plain SAC" not in flagged  # within 10 %: flat
    # 10, 20 and 30 ms a step: 50, 100 and 150 s at 5,000 steps; the third run follows the first on its worker
    assert budget_steps == 5_000
    assert "Estimate: 3 training runs, 0.08 worker-hours, **0.06 h (4 min) on 2 quiet workers**" in text
