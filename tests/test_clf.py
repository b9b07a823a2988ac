"""CLF design: the paper's presets, the Riccati residual, python-control's LQR without python-control."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sacclf_core import ClfDesignError, design_clf, make_system


def test_nct_preset_gives_paper_P() -> None:
    clf = design_clf(make_system("nct"))
    np.testing.assert_allclose(clf.P, np.diag([0.5, 1.0]), atol=1e-10)


def test_satellite_preset_gives_paper_P_to_three_digits() -> None:
    clf = design_clf(make_system("satellite"))
    paper = {(0, 0): 1.657, (1, 1): 1.109, (2, 2): 1.611, (3, 3): 1.444, (4, 4): 0.128, (5, 5): 1.284,
             (0, 3): 0.872, (1, 4): 0.115, (2, 5): 0.797}
    for (i, j), v in paper.items():
        assert clf.P[i, j] == pytest.approx(v, abs=1.5e-3), (i, j)


def test_P_solves_the_riccati_equation(system) -> None:
    clf = design_clf(system)
    assert clf.riccati_residual() < 1e-8
    np.testing.assert_allclose(clf.P, clf.P.T)
    assert np.linalg.eigvalsh(clf.P).min() > 0


def test_unit_design_is_identity(system) -> None:
    np.testing.assert_array_equal(design_clf(system, "unit").P, np.eye(system.k))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Q": -np.eye(2)}, "Q must be positive semi-definite"),
        ({"R": 0.0}, "R must be positive definite"),
        ({"Q": np.eye(3)}, r"Q must be a scalar or have shape \(2, 2\), got shape \(3, 3\)"),
        ({"method": "cholesky"}, "method must be 'lqr' or 'unit'"),
    ],
)
def test_bad_weights_are_refused(kwargs, match) -> None:
    with pytest.raises(ClfDesignError, match=match):
        design_clf(make_system("nct"), **kwargs)


def test_lqr_gain_stabilises_the_linearisation(system) -> None:
    clf = design_clf(system)
    assert clf.K.shape == (system.m, system.k)
    assert np.linalg.eigvals(clf.A - clf.B @ clf.K).real.max() < 0
    # K = R^-1 B' P: the gain and P come from the same Riccati solution
    np.testing.assert_allclose(clf.K, np.linalg.solve(clf.R, clf.B.T @ clf.P), atol=1e-9)


@pytest.mark.parametrize("weights", [{}, {"Q": 2.0, "R": 0.5}, {"Q": 10.0, "R": 3.0}])
def test_the_design_is_python_controls_lqr_to_the_bit(system, weights) -> None:
    import control

    clf = design_clf(system, **weights)
    K, S, _ = control.lqr(clf.A, clf.B, clf.Q, clf.R)
    np.testing.assert_array_equal(clf.K, K)
    np.testing.assert_array_equal(clf.P, 0.5 * (S + S.T))


def test_weights_python_control_calls_asymmetric_are_refused_as_it_refused_them() -> None:
    Q = np.diag([1.0, 2.0])
    Q[0, 1] = 1e-13  # within design_clf's own tolerance, not within python-control's
    with pytest.raises(ClfDesignError, match="no stabilising solution: Q must be a symmetric matrix"):
        design_clf(make_system("nct"), Q=Q)


def test_a_design_imports_neither_python_control_nor_matplotlib() -> None:
    code = ("import json, sys\nfrom sacclf_core import design_clf, make_system\ndesign_clf(make_system('satellite'))\n"
            "print(json.dumps([m for m in ('control', 'matplotlib', 'scipy.signal') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_unstabilisable_system_is_refused() -> None:
    from sacclf_core.systems.nct import NCT

    class Unactuated(NCT):
        def g(self, x):
            return np.zeros((2, 1))

    with pytest.raises(ClfDesignError, match=r"\(A, B\) is not stabilisable: the mode at eigenvalue 3.8\d* is not"):
        design_clf(Unactuated())
