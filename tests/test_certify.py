"""The certified region (sacclf_core.certify): sound on plants whose feasible region is known in
closed form, feasible under the exact solver wherever it says so, its bound above every quadratic,
bad input refused; ``sacclf check``; the certificate a training run keeps."""

from __future__ import annotations

import itertools
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from _support import TINY

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.certify import START_SEED, certify, start_states
from sacclf_core.cli import main as cli_main
from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.region import Polar, quadratic_bound
from sacclf_core.safety.condition import SAMPLED_UTOL
from sacclf_core.systems import System

A, B, U_MAX = 1.0, 1.0, 1.0  # the scalar plant: xdot = A x + B u, |u| <= U_MAX
P_SCALAR = 1.0 + math.sqrt(2.0)  # its Riccati solution for Q = R = 1: p^2 - 2 p - 1 = 0
START = 0.9


class UnstableScalar(System):
    """xdot = x + u with |u| <= 1, starts uniform in [-0.9, 0.9]: no command holds |x| >= 1."""

    desired_state = (0.0,)
    action_low, action_high = (-U_MAX,), (U_MAX,)

    def f(self, x):
        return [A * x[0]]

    def g(self, x):
        return [[B]]

    def sample_initial_state(self, rng):
        return rng.uniform(-START, START, size=1)


class DoubleIntegrator(System):
    """x1' = x2, x2' = u with |u| <= 1."""

    desired_state = (0.0, 0.0)
    action_low, action_high = (-1.0,), (1.0,)

    def f(self, x):
        return [x[1], 0.0]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return rng.uniform(-1.0, 1.0, size=2)


# ------------------------------------------------------------------------------ known answers
def scalar_continuous_level(eta: float) -> float:
    """By hand: L_fV + L_gV u + eta V = 2p x (A x + B u) + eta p x^2 is least at u = -sign(x) U_MAX,
    p x^2 (2A + eta) - 2p B U_MAX |x|, <= 0 exactly for |x| <= 2 B U_MAX / (2A + eta)."""
    return P_SCALAR * (2.0 * B * U_MAX / (2.0 * A + eta)) ** 2


def scalar_sampled_level(eta: float, dt: float) -> float:
    """By hand: RK4 on xdot = A x + B u with u held is x+ = R x + (R - 1) (B / A) u, R = 1 + z + z^2/2
    + z^3/6 + z^4/24, z = A dt (exact on the shifted state x + B u / A). min over |u| <= U_MAX of
    |x+| is max(0, R|x| - beta U_MAX), beta = (R - 1) B / A; V(x+) <= exp(-eta dt) V(x) exactly for
    |x| <= beta U_MAX / (R - exp(-eta dt / 2))."""
    z = A * dt
    R = 1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0
    beta = (R - 1.0) * B / A
    return P_SCALAR * (beta * U_MAX / (R - math.exp(-eta * dt / 2.0))) ** 2


@pytest.mark.parametrize("eta", [0.1, 0.3, 1.0])
def test_scalar_plant_continuous_level_is_below_the_closed_form_and_close_to_it(eta: float) -> None:
    plant = UnstableScalar()
    clf = design_clf(plant)
    assert clf.P[0, 0] == pytest.approx(P_SCALAR)
    cert = certify(plant, clf, FilterParams(eta0=eta, condition="continuous"), starts=200, c_limit=4.0, samples=400)
    truth = scalar_continuous_level(eta)
    assert cert.c_star <= truth * (1.0 + 1e-9)
    assert cert.c_star >= 0.97 * truth
    # the estimate found the infeasible states just beyond, and the search stopped there
    assert truth <= cert.c_estimate <= 1.1 * truth
    assert cert.stopped_by in ("resolution", "infeasible")
    assert not [d for d in cert.disagreements if d["kind"] == "contradiction"]


@pytest.mark.parametrize("eta", [0.1, 0.3])
def test_scalar_plant_sampled_level_is_below_the_closed_form_and_close_to_it(eta: float) -> None:
    plant = UnstableScalar()
    cert = certify(plant, design_clf(plant), FilterParams(eta0=eta, condition="sampled"), starts=200, c_limit=4.0,
                   samples=400)
    truth = scalar_sampled_level(eta, plant.default_dt)
    assert cert.c_star <= truth * (1.0 + 1e-9)
    assert cert.c_star >= 0.97 * truth


def test_scalar_plant_starts_outside_the_region_and_the_eta0_that_holds_them_all() -> None:
    """At eta0 = 0.3 the region is |x| <= 2 / 2.3 = 0.87 while starts reach 0.9: the share inside,
    the worst start and the eta0 2 / max|x0| - 2 that holds every start are all known by hand."""
    plant = UnstableScalar()
    cert = certify(plant, design_clf(plant), FilterParams(eta0=0.3, condition="continuous"), starts=1000, samples=400)
    x0 = start_states(plant, 1000)[:, 0]
    assert cert.share_inside == pytest.approx(np.mean(np.abs(x0) <= 2.0 / 2.3), abs=0.005)
    assert 0.9 < cert.share_inside < 1.0
    # the starts beyond a state found infeasible are outside whatever the budget, and are among those outside
    assert scalar_continuous_level(0.3) <= cert.c_infeasible
    assert 0.0 < cert.share_beyond <= 1.0 - cert.share_inside
    assert cert.share_beyond == pytest.approx(np.mean(P_SCALAR * x0**2 > cert.c_infeasible))
    assert cert.worst_start.x[0] == pytest.approx(x0[np.argmax(np.abs(x0))]) and not cert.worst_start.inside
    eta_all = 2.0 / np.max(np.abs(x0)) - 2.0
    assert cert.eta0_all_starts is not None
    assert eta_all - 0.02 <= cert.eta0_all_starts <= eta_all + 1e-9
    advice = " ".join(cert.advice())
    assert "--set filter.eta0=0.2" in advice and "widen the actuator box" in advice


def double_integrator_level(eta: float) -> float:
    """The continuous condition of the double integrator: at e = rho s (s'Ps = 1) it reads
    rho^2 (2 s'PAs + eta) - 2 rho |(Ps)_2| <= 0, so it fails first at rho(s) = 2 |(Ps)_2| / (2 s'PAs + eta)
    where the bracket is positive; c* = min over s of rho(s)^2, by a dense sweep of s."""
    P = design_clf(DoubleIntegrator()).P
    Amat = np.array([[0.0, 1.0], [0.0, 0.0]])
    th = np.linspace(0.0, 2.0 * np.pi, 2_000_001)
    S = np.stack([np.cos(th), np.sin(th)], axis=1)
    S /= np.sqrt(np.einsum("ij,jk,ik->i", S, P, S))[:, None]
    den = 2.0 * np.einsum("ij,jk,ik->i", S, P @ Amat, S) + eta
    rho = 2.0 * np.abs(S @ P[:, 1]) / np.where(den > 0, den, np.nan)
    return float(np.nanmin(rho) ** 2)


def test_double_integrator_continuous_level_is_below_the_swept_closed_form() -> None:
    plant = DoubleIntegrator()
    truth = double_integrator_level(0.1)
    cert = certify(plant, design_clf(plant), FilterParams(eta0=0.1, condition="continuous"), starts=100,
                   c_limit=4.0 * truth, samples=400)
    assert cert.c_star <= truth * (1.0 + 1e-6)
    assert cert.c_star >= 0.95 * truth


# ------------------------------------------------------------------------------ the exact solver agrees
def _states_inside(system, clf, c_star: float, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """n states drawn uniformly in {V(e) <= c_star} (whitened coordinates), and some on its boundary."""
    polar = Polar(system, clf.P, math.sqrt(c_star))
    out = []
    while len(out) < n:
        d = rng.normal(size=system.k)
        rho = math.sqrt(c_star) * (1.0 if len(out) % 4 == 0 else rng.uniform() ** (1.0 / system.k))
        try:
            out.append(np.asarray(system.state_from_error(polar.T @ (rho * d / np.linalg.norm(d)))))
        except ConfigError:
            continue
    return out


@pytest.mark.parametrize(("name", "condition", "eta", "budget"), [
    ("nct", "sampled", 0.1, 20_000), ("nct", "continuous", 0.1, 20_000),
    ("satellite", "continuous", 0.3, 1500), ("satellite", "sampled", 0.1, 1500),
])
def test_states_inside_the_region_are_feasible_under_the_exact_solver(name: str, condition: str, eta: float,
                                                                      budget: int) -> None:
    """Every state the certificate covers has a command that meets the condition: the filter's
    exact solver finds one with no slack, whatever the proposal (the box's corners), and the
    condition's value there is <= 0 to the solver's tolerance (what moving the command by its
    settling tolerance changes)."""
    system = make_system(name)
    clf = design_clf(system)
    params = FilterParams(eta0=eta, condition=condition, model="nominal")
    cert = certify(system, clf, params, starts=100, max_cells=budget, samples=200)
    assert cert.c_star > 0.0
    flt = CLFQPFilter(system, clf, params)
    corners = [np.array(c) for c in itertools.product(*zip(system.action_low, system.action_high, strict=True))]
    rng = np.random.default_rng(3)
    for x in _states_inside(system, clf, cert.c_star, 60, rng):
        for u_rl in corners[:4]:
            flt.reset()
            res = flt.filter(x, u_rl)
            assert res.slack == 0.0, (x.tolist(), u_rl.tolist(), res.slack)
            # met, to the solver's tolerance: the filter stops on the condition's boundary when it is active,
            # its command settled to SAMPLED_UTOL of the box's width; q may exceed 0 by what that moves it
            q = flt.measure(x, res.u).q
            step = SAMPLED_UTOL * float(np.max(np.subtract(system.action_high, system.action_low)))
            moved = max(abs(flt.measure(x, res.u + sign * step * np.eye(system.m)[j]).q - q)
                        for j in range(system.m) for sign in (-1.0, 1.0))
            assert q <= moved + 1e-12 * max(1.0, res.V), (x.tolist(), res.u.tolist(), q, moved)


# ------------------------------------------------------------------------------ the bound
@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_the_cell_bound_is_never_below_a_quadratics_maximum(k: int) -> None:
    """Without the allowance (kappa = 1) the bound is the interpolant's: for a quadratic, its exact
    interpolant, so the bound is at least the quadratic's maximum over the box (corners included)."""
    rng = np.random.default_rng(k)
    polar = Polar(make_system("satellite" if k == 6 else "nct"), np.eye(6 if k == 6 else 2), 1.0)
    pairs = list(itertools.combinations(range(k), 2))
    offsets = np.array([np.zeros(k), *np.eye(k), *(-np.eye(k)), *[np.eye(k)[i] + np.eye(k)[j] for i, j in pairs]])
    index = (np.array([i for i, _ in pairs], dtype=np.intp), np.array([j for _, j in pairs], dtype=np.intp))
    if k in (2, 6):
        assert np.array_equal(offsets, polar.offsets)
    corners = np.array(list(itertools.product(*[(-1.0, 1.0)] * k)))
    for _ in range(100):
        M = rng.normal(size=(k, k))
        H, g, c, h = M + M.T, rng.normal(size=k), rng.normal(), rng.uniform(0.1, 2.0, size=k)

        def q(D, H=H, g=g, c=c):
            return c + D @ g + 0.5 * np.einsum("ij,jk,ik->i", D, H, D)

        bound, _ = quadratic_bound(q(offsets * h), h, index, kappa=1.0)
        inside = np.vstack([rng.uniform(-1.0, 1.0, size=(5000, k)), corners]) * h
        assert bound >= float(np.max(q(inside))) - 1e-9


# ------------------------------------------------------------------------------ refused input
def test_bad_input_is_refused_with_a_clear_error() -> None:
    nct = make_system("nct")
    clf = design_clf(nct)
    with pytest.raises(ConfigError, match="system must be a ControlAffineSystem"):
        certify("nct", clf)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="clf must be a QuadraticCLF"):
        certify(nct, np.eye(2))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"clf.P must have shape \(6, 6\) for satellite"):
        certify(make_system("satellite"), clf)
    with pytest.raises(ConfigError, match="params must be a FilterParams"):
        certify(nct, clf, {"eta0": 0.1})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="condition must be one of"):
        certify(nct, clf, condition="discrete")
    for kwargs, match in (({"starts": 0}, "starts"), ({"resolution": 0.0}, "resolution"),
                          ({"c_limit": -1.0}, "c_limit"), ({"dt": 0.0}, "dt"), ({"max_cells": 0}, "max_cells"),
                          ({"eta_tolerance": 0.0}, "eta_tolerance")):
        with pytest.raises(ConfigError, match=match):
            certify(nct, clf, **kwargs)


def test_the_start_states_are_the_shared_ones() -> None:
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED

    assert START_SEED == SHARED_EVAL_SEED
    env_start = make_system("nct").sample_initial_state(np.random.default_rng(SHARED_EVAL_SEED + 3))
    assert start_states(make_system("nct"), 4)[3].tolist() == env_start.tolist()


# ------------------------------------------------------------------------------ sacclf check
def test_check_prints_the_certificate_as_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["check", "--env", "nct", "--set", "filter.eta0=0.1", "--starts", "100", "--samples", "200",
                     "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["condition"] == "sampled" and out["eta0"] == 0.1 and out["configured"] is True
    assert out["c_star"] > 6.0 and out["share_inside"] == 1.0 and out["advice"] == []
    assert set(out["worst_start"]) == {"x", "V", "inside", "margin"} and out["worst_start"]["inside"]
    assert out["eta0_all_starts"] >= 0.1 and out["time_s"] > 0.0 and out["method"]
    assert list(out["certificates"]) == ["sampled"]


def test_check_says_which_share_of_the_starts_is_outside_and_what_to_change(
        capsys: pytest.CaptureFixture[str]) -> None:
    status = cli_main(["check", "--env", "test_certify:UnstableScalar", "--set", "filter.eta0=0.3", "--condition",
                       "both", "--starts", "400", "--samples", "200"])
    out, err = capsys.readouterr()
    assert status == 1
    assert "of the start states lie outside the certified region of the sampled condition" in err
    assert out.count("condition at eta0 = 0.3") == 2 and "[configured]" in out
    assert "start states inside   " in out and "start states beyond   " in out and "worst start" in out
    assert "to change" in out
    assert "--set filter.eta0=" in out


def test_check_refuses_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["check"]) == 2
    assert "--env is required" in capsys.readouterr().err
    assert cli_main(["check", "--env", "nct", "--set", "filter.eta0=-1"]) == 2
    assert "eta0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["check", "--env", "nct", "--resolution", "0"])


# ------------------------------------------------------------------------------ the run record
def test_a_training_run_keeps_the_certificate_and_warns_when_starts_lie_outside(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from sacclf_core.training import Runner

    cfg = RunConfig.for_env("test_certify:UnstableScalar").with_overrides(
        ["total_steps=50", "final_eval=false", "checkpoint_interval=0", "filter.eta0=0.3",
         "filter.condition=continuous", *TINY])
    with caplog.at_level(logging.WARNING, logger="sacclf_core.training.record"):
        Runner(cfg, tmp_path / "run").run()
    cert = json.loads((tmp_path / "run" / "certificate.json").read_text())
    assert cert["condition"] == "continuous" and cert["eta0"] == 0.3
    assert cert["c_star"] <= scalar_continuous_level(0.3) * (1.0 + 1e-9) and cert["share_inside"] < 1.0
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds.index("start") < kinds.index("certificate") < kinds.index("end")  # computed beside training
    entry = events[kinds.index("certificate")]
    assert entry["step"] == 0 and entry["certificate"]["c_star"] == cert["c_star"]
    assert any("lie outside the certified region" in r.getMessage() for r in caplog.records)
