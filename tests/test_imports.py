"""Dependency direction: the numerics never pull in torch, stable-baselines3 or viser."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("torch", "stable_baselines3", "viser")
CORE = ("sacclf_core.systems", "sacclf_core.clf", "sacclf_core.safety", "sacclf_core.safety.wrapper",
        "sacclf_core.envs", "sacclf_core.baselines", "sacclf_core.evaluation")


def test_core_modules_import_no_learning_or_gui_stack() -> None:
    code = (
        "import importlib, json, sys\n"
        f"for m in {CORE!r}: importlib.import_module(m)\n"
        "import sacclf_core.safety.qp as qp, numpy as np\n"
        "qp.solve_proxsuite(np.zeros(1), np.ones(1), 1.0, -np.ones(1), np.ones(1))\n"  # lazy imports too
        f"print(json.dumps([m for m in {FORBIDDEN!r} if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
