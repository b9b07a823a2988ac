"""The package builds without a warning: setuptools reads pyproject.toml and builds the editable
wheel (what ``pip install -e .`` does) with none to give."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_pyproject_gives_setuptools_nothing_to_warn_about(monkeypatch) -> None:
    """The same configuration step ``pip install -e .`` runs (before 2027-02-18 a license as a TOML
    table was a deprecation warning there, later an error)."""
    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution

    monkeypatch.chdir(ROOT)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), ROOT / "pyproject.toml")
    assert not caught, [f"{w.category.__name__}: {w.message}" for w in caught]
    assert dist.metadata.license_expression == "MIT"


def test_the_editable_build_gives_no_warning(tmp_path: Path) -> None:
    """setuptools' editable build, as pip runs it, every warning shown: none comes (a flat layout
    under an import hook gave one, "Editable installation ... folders in your working directory")."""
    code = ("import warnings, sys; warnings.simplefilter('always'); from setuptools import build_meta; "
            "print(build_meta.build_editable(sys.argv[1]))")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    wheel = tmp_path / res.stdout.strip().splitlines()[-1]
    assert wheel.is_file() and wheel.name.startswith("sacclf-")
    warned = re.findall(r"^\S+\.py:\d+: (\w+): (.*)$", res.stderr, re.MULTILINE)  # warnings' own format
    assert not warned, res.stderr


def test_the_docs_extra_is_what_setup_installs() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(r.startswith("mkdocs-material") for r in extras["docs"])
    assert '-e ".[test,docs]"' in (ROOT / "scripts" / "setup.sh").read_text()
    assert "bash scripts/docs.sh" in (ROOT / ".ci" / "run").read_text()
