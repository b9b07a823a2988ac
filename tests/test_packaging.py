"""The package builds without a warning: setuptools reads pyproject.toml with none to give."""

from __future__ import annotations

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


def test_the_docs_extra_is_what_setup_installs() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(r.startswith("mkdocs-material") for r in extras["docs"])
    assert '-e ".[test,docs]"' in (ROOT / "scripts" / "setup.sh").read_text()
    assert "bash scripts/docs.sh" in (ROOT / ".ci" / "run").read_text()
