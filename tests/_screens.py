"""Screenshots for the manual: the browser tests save them into ``docs/images/screenshots/``.

Each test run overwrites them (the folder is not committed) and records in ``manifest.json`` the
commit each was taken at, so the docs build (``docs/_hooks/hooks.py``) can refuse pictures of
another commit.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SCREENSHOTS = ROOT / "docs" / "images" / "screenshots"


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def docs_screenshot(target: Any, name: str, path: Path | None = None) -> Path:
    """Save a screenshot of ``target`` (a Playwright page or locator) as ``<name>.png`` for the
    manual (or at ``path``), and record the commit it was taken at."""
    out = path or SCREENSHOTS / f"{name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    target.screenshot(path=str(out))
    if path is None:
        manifest = SCREENSHOTS / "manifest.json"
        try:
            taken = json.loads(manifest.read_text())
        except (OSError, json.JSONDecodeError):
            taken = {}
        taken[name] = {"commit": _commit(), "time_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
        tmp = manifest.with_name(f".manifest.{os.getpid()}.tmp")  # two test sessions may write at once
        tmp.write_text(json.dumps(taken, indent=1, sort_keys=True) + "\n")
        tmp.replace(manifest)
    return out
