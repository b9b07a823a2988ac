"""``sacclf train`` without ``--quiet``: the line that names the selected policy is written above
the progress bar, on a line of its own, and the summary names it again above the final table."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from _support import TINY

ROOT = Path(__file__).resolve().parent.parent


def test_the_selected_policy_is_not_lost_in_the_progress_bar(tmp_path: Path) -> None:
    sets = [*TINY, "env.horizon=40", "eval_episodes=1", "learn.select_every=80", "learn.select_episodes=1",
            "checkpoint_interval=0"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "sacclf_core.cli", "train", "--env", "nct", "--steps", "160",
                           "--out", str(tmp_path / "run"), *[a for s in sets for a in ("--set", s)]],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "SAC-CLF" in proc.stderr and "160/160" in proc.stderr  # the bar was drawn
    # the bar redraws itself after "\r"; a log line written into it would share its fragment
    fragments = re.split(r"[\r\n]", proc.stderr)
    logged = [f for f in fragments if "final policy: the one of step" in f]
    assert logged and all(f.startswith("INFO sacclf_core.training.selection: final policy") for f in logged), logged
    assert re.search(r"^final policy: the one of step \d+, selected for its mean return", proc.stdout, re.M)
    assert proc.stdout.index("final policy:") < proc.stdout.index("final evaluation: mean over 1 episode")
