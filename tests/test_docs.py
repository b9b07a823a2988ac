"""The manual cannot go stale: its references are generated and complete, its examples run.

- Every ``RunConfig`` field has a description and is on the generated configuration page, with
  the range its validator allows; every command-line option has help and is on the CLI page.
- Every ``python`` block of ``docs/*.md`` runs (each page's blocks in order, in one fresh
  interpreter in an empty directory), and every ``pycon`` block passes as a doctest.
- The walk-throughs (getting started, the tutorial) run as written, their ``sacclf`` commands
  too, with the step counts, seconds, episodes, seeds and workers cut short.
- Every ``sacclf`` and ``sacclf-dashboard`` command in a ``bash`` block of the docs or the README
  parses with the real parsers, and its ``--set`` assignments pass the configuration's checks.
- The README is the front door (at most about 200 lines, the two set-up commands first), and no
  module docstring is longer than about 15 lines.
"""

from __future__ import annotations

import ast
import dataclasses
import doctest
import json
import os
import re
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_hooks"))

import reference  # noqa: E402

PAGES = sorted(p for p in DOCS.rglob("*.md") if "_hooks" not in p.parts and "results" not in p.parts)
#: pages whose commands run as written (shortened), in order with their Python blocks
WALKTHROUGHS = ("getting-started.md", "tutorial-own-plant.md")
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```\s*$", re.MULTILINE | re.DOTALL)
SNIPPET = re.compile(r'^--8<-- "([^"]+)"\s*$', re.MULTILINE)
#: how a walk-through's command is cut short: (option, value it runs with)
SHORT = {"--steps": "300", "--seconds": "2", "--episodes": "2", "--seeds": "1", "--workers": "1"}
#: longest module docstring, in lines
DOCSTRING_LINES = 15


def blocks(page: Path) -> list[tuple[str, str]]:
    """(language, code) of the fenced blocks of ``page``, snippets included as MkDocs includes them."""
    text = page.read_text()
    return [(lang, SNIPPET.sub(lambda m: (ROOT / m.group(1)).read_text(), code)) for lang, code in FENCE.findall(text)]


def commands(code: str) -> list[str]:
    """The command lines of a bash block (continuations joined, comments dropped)."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        line = line.split(" #", 1)[0].strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


# --------------------------------------------------------------------------- the references
def test_every_config_field_has_a_description_and_is_on_the_page() -> None:
    fields = reference.config_fields()
    keys = [f.key for f in fields]
    assert {"filter.eta0", "sac.net_arch", "learn.filter_aware", "seed", "env.name"} <= set(keys)
    missing = [f.key for f in fields if not f.meaning]
    assert not missing, f"RunConfig fields without a description (add them to the class's Attributes:): {missing}"
    page = reference.config_reference_markdown()
    for f in fields:
        assert f"### `{f.key}`" in page, f.key
        assert f.allowed and not f.allowed.startswith("unknown key"), (f.key, f.allowed)
    # the values are the code's own: defaults, the paper preset and the validator's range
    by_key = {f.key: f for f in fields}
    assert by_key["filter.eta0"].allowed == "in (0, 100]"
    assert by_key["filter.condition"].defaults == {"nct": "sampled", "satellite": "sampled"}
    assert by_key["filter.condition"].paper == {"nct": "continuous", "satellite": "continuous"}
    assert by_key["learn.filter_aware"].defaults == {"nct": False, "satellite": True}


def test_a_field_without_a_description_is_found() -> None:
    """The check above would see a field that the class docstring leaves out."""

    @dataclasses.dataclass
    class Probe:
        """A probe.

        Attributes:
            documented: described, over
                two lines.
        """

        documented: int = 0
        undocumented: int = 0

    docs = reference.attribute_docs(Probe)
    assert docs == {"documented": "described, over two lines."}


def test_every_cli_option_has_help_and_is_on_the_page() -> None:
    cmds = reference.cli_commands()
    names = {c.name for c in cmds}
    assert {"sacclf", "sacclf train", "sacclf sweep", "sacclf study", "sacclf-dashboard"} <= names
    missing = [(c.name, o.flags) for c in cmds for o in c.options if not o.help.strip()]
    assert not missing, f"options without help text: {missing}"
    page = reference.cli_reference_markdown()
    for c in cmds:
        assert f"## `{c.name}`" in page
        for o in c.options:
            assert f"| `{o.flags}` |" in page, (c.name, o.flags)


# --------------------------------------------------------------------------- the examples
def _python_pages() -> list[Path]:
    return [p for p in PAGES if any(lang == "python" for lang, _ in blocks(p)) or p.name in WALKTHROUGHS]


def _shorten(cmd: str) -> list[str]:
    args = shlex.split(cmd)
    for i, a in enumerate(args[:-1]):
        if a in SHORT:
            args[i + 1] = SHORT[a]
        if a == "--set" and args[i + 1].startswith("total_steps="):
            args[i + 1] = "total_steps=300"
    return args


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["MPLBACKEND"] = "Agg"
    return env


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


#: runs one page's code in one interpreter, in order: its Python blocks in one namespace, its
#: ``sacclf`` commands through the console script's own function, and the dashboard as a process
#: that serves the page until it is stopped with Ctrl-C
DRIVER = r"""
import json, signal, subprocess, sys, time
from sacclf_core.cli import main

ns = {"__name__": "__main__"}
for kind, payload in json.load(open(sys.argv[1])):
    if kind == "python":
        exec(compile(payload, "<a block of the page>", "exec"), ns)
    elif kind == "sacclf":
        print("$ sacclf", " ".join(payload), flush=True)
        rc = main(payload)
        if rc:
            sys.exit(f"sacclf {' '.join(payload)}: exit status {rc}")
    else:
        print("$", " ".join(payload), flush=True)
        proc = subprocess.Popen(payload, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        lines, deadline = [], time.monotonic() + 180
        while time.monotonic() < deadline and not any("http://" in ln for ln in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
        if not any("http://" in ln for ln in lines) or proc.returncode != 0:
            sys.exit("the dashboard did not serve its page and stop cleanly:\n" + "".join(lines) + out)
"""


def page_steps(page: Path) -> list[tuple[str, object]]:
    """What running ``page`` means: its Python blocks, and on a walk-through its commands (shortened)."""
    steps: list[tuple[str, object]] = []
    for lang, code in blocks(page):
        if lang == "python":
            steps.append(("python", code))
        elif lang == "bash" and page.name in WALKTHROUGHS:
            for cmd in commands(code):
                args = _shorten(cmd)
                if args[0] == "sacclf":
                    steps.append(("sacclf", args[1:]))
                elif args[0] == "sacclf-dashboard":
                    steps.append(("dashboard", [_bin(args[0]), *args[1:]]))
                # else: the set-up commands, which the suite itself stands on
    return steps


@pytest.mark.parametrize("page", _python_pages(), ids=lambda p: p.relative_to(DOCS).as_posix())
def test_the_pages_code_runs(page: Path, tmp_path: Path) -> None:
    """The page's Python blocks, in order, in one fresh interpreter in an empty directory; on a
    walk-through its commands too, where they stand."""
    steps = page_steps(page)
    if page.name in WALKTHROUGHS:
        assert sum(kind != "python" for kind, _ in steps) >= 2, "a walk-through runs none of its commands"
    (tmp_path / "steps.json").write_text(json.dumps(steps))
    (tmp_path / "driver.py").write_text(DRIVER)
    res = subprocess.run([sys.executable, "driver.py", "steps.json"], cwd=tmp_path, env=_env(), capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, f"{page.name}:\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}"


@pytest.mark.parametrize("page", [p for p in PAGES if any(lang == "pycon" for lang, _ in blocks(p))],
                         ids=lambda p: p.relative_to(DOCS).as_posix())
def test_the_pages_doctests_pass(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    parser = doctest.DocTestParser()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tried = 0
    for i, (lang, code) in enumerate(blocks(page)):
        if lang != "pycon":
            continue
        test = parser.get_doctest(textwrap.dedent(code), {}, f"{page.name}[{i}]", str(page), 0)
        runner.run(test)
        tried += len(test.examples)
    res = runner.summarize(verbose=False)
    assert tried and res.failed == 0, f"{res.failed} doctest example(s) of {page.name} failed"


# --------------------------------------------------------------------------- every command parses
def _all_commands() -> list[tuple[str, str]]:
    out = []
    for page in [*PAGES, ROOT / "README.md"]:
        for lang, code in blocks(page):
            if lang != "bash":
                continue
            for cmd in commands(code):
                words = shlex.split(cmd)
                # `bash scripts/setup.sh && .venv/bin/sacclf-dashboard`: each part of a && chain
                for part in " ".join(shlex.quote(w) for w in words).split(" '&&' ") if "&&" in words else [cmd]:
                    head = shlex.split(part)[0]
                    if Path(head).name in ("sacclf", "sacclf-dashboard"):
                        out.append((page.name, part))
    return out


def test_every_documented_command_parses() -> None:
    from app.__main__ import build_parser as dashboard_parser
    from sacclf_core.cli import build_parser
    from sacclf_core.config import RunConfig

    found = _all_commands()
    assert len(found) >= 30, found
    for where, cmd in found:
        args = shlex.split(cmd)
        parser = dashboard_parser() if Path(args[0]).name == "sacclf-dashboard" else build_parser()
        try:
            ns = parser.parse_args(args[1:])
        except SystemExit as e:  # argparse's error: it printed why
            raise AssertionError(f"{where}: `{cmd}` does not parse: {e}") from None
        sets = getattr(ns, "set", None) or getattr(ns, "overrides", None) or []
        if sets:
            RunConfig.for_env("nct").with_overrides(list(sets))


# --------------------------------------------------------------------------- the front door and the code
def test_the_readme_is_the_front_door() -> None:
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 210, len(lines)
    first = next(code for lang, code in blocks(ROOT / "README.md") if lang == "bash")
    assert commands(first)[:2] == ["bash scripts/setup.sh && .venv/bin/sacclf-dashboard",
                                   "bash scripts/setup.sh && .venv/bin/python -m pytest"]
    assert text.index("```bash") < text.index("\n## ")  # the commands come first
    assert "docs/dashboard.png" in text and "bash scripts/docs.sh" in text


#: Long docstrings whose move into the manual is still to come, with the safety layer's own
#: rework (its maintainers' part). The list may only shrink: a module that is short now fails the
#: test below until it leaves the list.
PENDING_DOCSTRINGS: set[str] = set()


def test_module_docstrings_are_short() -> None:
    """The reasoning and figures live in the manual (docs/design-notes.md); a module's docstring is
    a short summary with a link."""
    long = {}
    for pkg in ("sacclf_core", "app", "examples"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            doc = ast.get_docstring(ast.parse(path.read_text()), clean=False)
            if doc and doc.count("\n") + 1 > DOCSTRING_LINES:
                long[path.relative_to(ROOT).as_posix()] = doc.count("\n") + 1
    assert not {k: n for k, n in long.items() if k not in PENDING_DOCSTRINGS}, long
    assert not PENDING_DOCSTRINGS - set(long), f"short now, take them off PENDING_DOCSTRINGS: " \
                                               f"{sorted(PENDING_DOCSTRINGS - set(long))}"
