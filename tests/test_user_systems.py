"""A user's own system: defined outside the package, found by import path or registered by name,
refused with a message naming the system, the function and the fault when it cannot be used,
and trained, resumed and checked like the built-in ones."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from _support import TINY
from gymnasium.utils.env_checker import check_env

from sacclf_core import ConfigError, design_clf, make_system
from sacclf_core.config import RunConfig
from sacclf_core.envs import ControlEnv
from sacclf_core.systems import SYSTEMS, System, gym_id, register_system, system_class

ROOT = Path(__file__).resolve().parent.parent

#: a damped inverted pendulum written as a user would: plain lists from f and g
PLANT = '''
import math
import numpy as np
from sacclf_core.systems import System


class Balancer(System):
    """x = (angle, rate); upright at rest is the goal."""

    desired_state = (0.0, 0.0)
    action_low, action_high = (-6.0,), (6.0,)
    state_labels = ("angle", "rate")

    def f(self, x):
        return [x[1], 9.81 * math.sin(x[0]) - 0.2 * x[1]]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return rng.uniform(-0.2, 0.2, size=2)
'''


@pytest.fixture
def plant_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A module the package does not know, importable from a temporary directory."""
    name = f"userplant_{os.getpid()}_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(PLANT)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


class _Base(System):
    desired_state = (0.0, 0.0)
    action_low, action_high = (-1.0,), (1.0,)

    def f(self, x):
        return [x[1], -x[0]]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return rng.uniform(-1.0, 1.0, size=2)


# ------------------------------------------------------------------------------ defaults
def test_a_system_by_import_path_gets_the_defaults_and_a_gym_id(plant_module: str) -> None:
    name = f"{plant_module}:Balancer"
    system = make_system(name)
    assert (system.n, system.m, system.k, system.name) == (2, 1, 2, "balancer")
    x = np.array([0.1, -0.3])
    assert system.error(x).tolist() == x.tolist() and system.error_jacobian(x).tolist() == np.eye(2).tolist()
    assert system.state_cost(x) == pytest.approx(0.1**2 + 0.3**2)
    assert system.lqr_Q.tolist() == np.eye(2).tolist() and system.lqr_R.tolist() == [[1.0]]
    assert system.is_diverged(np.array([25.0, 0.0])) and not system.is_diverged(x)
    # the float path the sampled condition integrates is derived from f and g
    u = [0.7]
    assert system.nominal_floats(x.tolist(), u) == pytest.approx((system.f(x) + system.g(x) @ u).tolist())
    clf = design_clf(system)
    assert clf.riccati_residual() < 1e-8
    assert name in SYSTEMS and RunConfig.for_env(name).env.name == name
    env = gym.make(gym_id(name))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,)
    env.close()


def test_check_env_passes_on_a_user_systems_env(plant_module: str) -> None:
    check_env(ControlEnv(f"{plant_module}:Balancer"), skip_render_check=True)


def test_register_system_by_name() -> None:
    class Oscillator(_Base):
        pass

    register_system("user-oscillator", Oscillator)
    assert system_class("user-oscillator") is Oscillator
    assert make_system("user-oscillator").n == 2
    assert RunConfig.for_env("user-oscillator").env.name == "user-oscillator"
    assert gym.make("sacclf/user-oscillator-v0").unwrapped.system.name == "oscillator"
    with pytest.raises(ConfigError, match="'nct' is a built-in system"):
        register_system("nct", Oscillator)

    class Other(_Base):
        pass

    with pytest.raises(ConfigError, match="'user-oscillator' is already registered"):
        register_system("user-oscillator", Other)


def test_unknown_names_and_paths_are_refused(plant_module: str) -> None:
    with pytest.raises(ConfigError, match=r"env.name must be one of 'nct', 'satellite'.*or an import path.*'cartpole'"):
        RunConfig.for_env("cartpole")
    with pytest.raises(ConfigError, match=r"cannot import module 'no_such_module_xyz'"):
        system_class("no_such_module_xyz:Plant")
    with pytest.raises(ConfigError, match=rf"module '{plant_module}' has no attribute 'Nope'"):
        system_class(f"{plant_module}:Nope")
    with pytest.raises(ConfigError, match="math is not a System"):
        system_class(f"{plant_module}:math")


# ------------------------------------------------------------------------------ refusals
def _refused(cls: type, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        register_system(f"refused-{cls.__name__.lower()}", cls)
    assert f"refused-{cls.__name__.lower()}" not in SYSTEMS


def test_wrong_shape_of_f_is_refused() -> None:
    class ShortDrift(_Base):
        def f(self, x):
            return [x[1]]

    _refused(ShortDrift, r"system 'refused-shortdrift' \(.*ShortDrift\): f\(x\) must have shape \(2,\) "
                         r"\(n = 2 states, m = 1 inputs\), got shape \(1,\) at x_d")


def test_wrong_shape_of_g_is_refused() -> None:
    class FlatInput(_Base):
        def g(self, x):
            return [0.0, 1.0]

    _refused(FlatInput, r"system 'refused-flatinput' .*: g\(x\) must have shape \(2, 1\) .*got shape \(2,\) at x_d")


def test_non_finite_values_at_the_desired_state_are_refused() -> None:
    class Singular(_Base):
        def f(self, x):
            return [x[1], math.sin(x[0]) / x[0] - 1.0 if x[0] else math.nan]

    _refused(Singular, r"system 'refused-singular' .*: f\(x\) is not finite at x_d = \[0.0, 0.0\]")

    class NanInput(_Base):
        def g(self, x):
            return [[0.0], [1.0 / x[0] if x[0] else math.inf]]

    _refused(NanInput, r"system 'refused-naninput' .*: g\(x\) is not finite at x_d")


def test_a_desired_state_that_is_not_an_equilibrium_is_refused() -> None:
    class Tilted(_Base):
        desired_state = (0.3, 0.0)

        def f(self, x):
            return [x[1], 9.81 * math.sin(x[0])]

    _refused(Tilted, r"system 'refused-tilted' .*: x_d = \[0.3, 0.0\] is not an equilibrium of f: "
                     r"f\(x_d\) = \[0.0, 2.899\d*\], must be 0")


def test_an_unstabilisable_linearisation_is_refused() -> None:
    class Uncontrolled(System):
        """The second state grows and no input reaches it."""

        desired_state = (0.0, 0.0)
        action_low, action_high = (-1.0,), (1.0,)

        def f(self, x):
            return [-x[0], x[1]]

        def g(self, x):
            return [[1.0], [0.0]]

        def sample_initial_state(self, rng):
            return rng.uniform(-1.0, 1.0, size=2)

    _refused(Uncontrolled, r"system 'refused-uncontrolled' .*: linearize\(\) at x_d is not stabilisable, no CLF "
                           r"can be designed: \(A, B\) is not stabilisable: the mode at eigenvalue 1 is not "
                           r"controllable")


def test_a_broken_initial_distribution_and_actuator_box_are_refused() -> None:
    class WrongStart(_Base):
        def sample_initial_state(self, rng):
            return rng.uniform(-1.0, 1.0, size=3)

    _refused(WrongStart, r"system 'refused-wrongstart' .*: sample_initial_state\(rng\) must return 2 finite "
                         r"numbers, got shape \(3,\)")

    class NoZero(_Base):
        action_low, action_high = (0.5,), (1.0,)

    _refused(NoZero, r"system 'nozero': the actuator box \[\[0.5\], \[1.0\]\] must contain the equilibrium "
                     r"command u_eq = \[0.0\] \(the command at x_d\)")


def test_refusals_come_before_training(tmp_path: Path) -> None:
    """A run on a refused system never starts: the CLI stops at the configuration."""
    (tmp_path / "badplant.py").write_text(textwrap.dedent('''
        from sacclf_core.systems import System

        class Bad(System):
            desired_state = (1.0, 0.0)
            action_low, action_high = (-1.0,), (1.0,)
            def f(self, x):
                return [x[1], -x[1]]
            def g(self, x):
                return [[0.0]]
            def sample_initial_state(self, rng):
                return rng.uniform(-1.0, 1.0, size=2)
    '''))
    out = tmp_path / "run"
    proc = _sacclf(["train", "--env", "badplant:Bad", "--steps", "50", "--out", str(out), "--quiet"], tmp_path)
    assert proc.returncode != 0
    assert "system 'badplant:Bad' (badplant:Bad): g(x) must have shape (2, 1)" in proc.stderr, proc.stderr
    assert not out.exists()


# ------------------------------------------------------------------------------ training through the CLI
def _sacclf(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(cwd), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sacclf_core.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_train_by_import_path_then_resume(tmp_path: Path) -> None:
    (tmp_path / "labplant.py").write_text(PLANT)
    run = tmp_path / "runs" / "balancer"
    sets = [a for s in [*TINY, "env.horizon=40", "checkpoint_interval=60", "eval_episodes=1"]
            for a in ("--set", s)]
    first = _sacclf(["train", "--env", "labplant:Balancer", "--steps", "120", "--out", str(run), "--quiet", *sets],
                    tmp_path)
    assert first.returncode == 0, first.stderr
    config = json.loads((run / "config.json").read_text())
    assert config["env"]["name"] == "labplant:Balancer" and config["env"]["horizon"] == 40
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 120
    resumed = _sacclf(["train", "--resume", str(run), "--steps", "200", "--quiet"], tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["step"] == 200
    steps = [json.loads(line)["step"] for line in (run / "steps.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] >= 199
    summary = json.loads((run / "summary.json").read_text())
    assert {"policy_filtered", "lqr", "clf_qp"} <= set(summary["evaluation"])
    evaluated = _sacclf(["evaluate", str(run), "--episodes", "1", "--json"], tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr
    assert "lqr" in json.loads(evaluated.stdout)["results"]


def test_simulate_by_import_path(tmp_path: Path) -> None:
    (tmp_path / "simplant.py").write_text(PLANT)
    proc = _sacclf(["simulate", "--env", "simplant:Balancer", "--controller", "clf-qp", "--seconds", "2",
                    "--plot", str(tmp_path / "sim.png")], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "J       =" in proc.stdout and (tmp_path / "sim.png").stat().st_size > 10_000


def test_the_example_systems_are_usable() -> None:
    sys.path.insert(0, str(ROOT)) if str(ROOT) not in sys.path else None
    for name in ("examples.pendulum:Pendulum", "examples.cartpole:CartPole"):
        system = make_system(name)
        assert design_clf(system).riccati_residual() < 1e-6
        check_env(ControlEnv(name), skip_render_check=True)
