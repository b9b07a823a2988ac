"""The configuration and CLI references of the manual, generated from the code.

:func:`config_fields` walks :class:`~sacclf_core.config.RunConfig` and its sections: each field's
``--set`` key, its type, its default (``RunConfig.for_env`` of each built-in system), its value
under the ``paper`` preset, the range its validator allows (read from the validator's own error
message for a value no field accepts) and its meaning (the ``Attributes:`` entry of the class
docstring). :func:`cli_commands` walks the ``argparse`` parsers of ``sacclf`` and
``sacclf-dashboard``. The MkDocs hook (``hooks.py``) renders both into the pages at build time;
``tests/test_docs.py`` fails when a field has no description or an option no help.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
from dataclasses import dataclass
from typing import Any

SYSTEMS = ("nct", "satellite")
#: a value that no field's validator accepts, so that its message names the allowed range
PROBE = "\u2203not-a-value"


@dataclass(frozen=True)
class Field:
    key: str  # the --set key: "filter.eta0", "seed"
    section: str  # "filter", "" for top-level keys
    type: str
    defaults: dict[str, Any]  # system -> default (RunConfig.for_env)
    paper: dict[str, Any]  # system -> value under RunConfig.preset("paper")
    allowed: str
    meaning: str


def attribute_docs(cls: type) -> dict[str, str]:
    """``{name: description}`` from the ``Attributes:`` section of ``cls``'s docstring."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    lines = doc.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:")
    except StopIteration:
        return out
    current = None
    base = None
    for ln in lines[start + 1:]:
        if not ln.strip():
            current = None
            continue
        indent = len(ln) - len(ln.lstrip())
        if base is None:
            base = indent
        if indent < base:
            break
        m = re.match(r"(\w+)(?: \([^)]*\))?:\s*(.*)", ln.strip())
        if indent == base and m:
            current = m.group(1)
            out[current] = m.group(2).strip()
        elif current is not None:
            out[current] = (out[current] + " " + ln.strip()).strip()
    return out


def _rst_to_md(text: str) -> str:
    """reST roles and literals of a docstring as Markdown code spans."""
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: "`" + m.group(1).split(".")[-1] + "`"
                  if m.group(0).startswith((":class:`~", ":meth:`~", ":func:`~")) else f"`{m.group(1)}`", text)
    return text.replace("``", "`")


def _section_classes() -> dict[str, type]:
    from sacclf_core.config import RunConfig

    out = {}
    probe = RunConfig()
    for f in dataclasses.fields(RunConfig):
        v = getattr(probe, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = type(v)
    return out


def _get(config: Any, key: str) -> Any:
    for part in key.split("."):
        config = getattr(config, part)
    return config


def _allowed(key: str) -> str:
    """The range the validator allows for ``key``, in its own words."""
    from sacclf_core.config import RunConfig
    from sacclf_core.errors import ConfigError

    try:
        RunConfig.for_env("nct").with_overrides([f"{key}={PROBE}"])
    except ConfigError as e:
        m = re.search(r"must be (?:a real number |an integer )?(.*?)(?:,? got |$)", str(e))
        if m:
            return m.group(1).strip().rstrip(",")
        return str(e)
    return "any text"


def config_fields() -> list[Field]:
    """Every field of ``RunConfig``, in declaration order, sections after the top-level keys."""
    from sacclf_core.config import RunConfig

    defaults = {s: RunConfig.for_env(s) for s in SYSTEMS}
    paper = {s: RunConfig.preset("paper", s) for s in SYSTEMS}
    sections = _section_classes()
    docs = {"": attribute_docs(RunConfig), **{name: attribute_docs(cls) for name, cls in sections.items()}}
    out: list[Field] = []
    groups = [("", RunConfig), *sections.items()]
    for section, cls in groups:
        for f in dataclasses.fields(cls):
            if section == "" and f.name in sections:
                continue
            key = f"{section}.{f.name}" if section else f.name
            out.append(Field(
                key=key, section=section, type=str(f.type),
                defaults={s: _get(c, key) for s, c in defaults.items()},
                paper={s: _get(c, key) for s, c in paper.items()},
                allowed=_allowed(key), meaning=_rst_to_md(docs[section].get(f.name, ""))))
    return out


def _value(v: Any) -> str:
    import json

    if isinstance(v, tuple):
        v = list(v)
    return f"`{json.dumps(v)}`"


def _per_system(values: dict[str, Any]) -> str:
    first = next(iter(values.values()))
    if all(v == first for v in values.values()):
        return _value(first)
    return "; ".join(f"{s}: {_value(v)}" for s, v in values.items())


SECTION_TITLES = {
    "": "Top-level keys",
    "env": "`env.*`: the environment",
    "clf": "`clf.*`: the CLF design",
    "filter": "`filter.*`: the CLF-QP safety filter",
    "sac": "`sac.*`: SAC (stable-baselines3) and torch",
    "learn": "`learn.*`: learning through the filter",
}


def config_reference_markdown() -> str:
    """The body of the configuration reference page."""
    fields = config_fields()
    lines: list[str] = []
    sections = list(dict.fromkeys(f.section for f in fields))
    lines += ["| key | type | default | `paper` preset | allowed |", "|---|---|---|---|---|"]
    for f in fields:
        lines.append(f"| [`{f.key}`](#{_anchor(f.key)}) | `{f.type}` | {_per_system(f.defaults)} | "
                     f"{_per_system(f.paper)} | {_cell(f.allowed)} |")
    lines.append("")
    for section in sections:
        lines += [f"## {SECTION_TITLES.get(section, f'`{section}.*`')}", ""]
        for f in (f for f in fields if f.section == section):
            differs = " **(differs from the default)**" if f.paper != f.defaults else ""
            lines += [f"### `{f.key}` {{#{_anchor(f.key)}}}", "", f.meaning or "*(no description)*", "",
                      f"- type: `{f.type}`; allowed: {f.allowed}",
                      f"- default: {_per_system(f.defaults)}",
                      f"- `paper` preset: {_per_system(f.paper)}{differs}",
                      f"- set it: `--set {f.key}=...`", ""]
    return "\n".join(lines)


def _cell(text: str) -> str:
    """``text`` inside a Markdown table cell."""
    return text.replace("|", "\\|")


def _anchor(key: str) -> str:
    return key.replace(".", "-").replace("_", "-")


# --------------------------------------------------------------------------- the command lines
@dataclass(frozen=True)
class Option:
    flags: str
    metavar: str
    default: str
    help: str


@dataclass(frozen=True)
class Command:
    name: str  # "sacclf train", "sacclf-dashboard"
    usage: str
    description: str
    options: list[Option]


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    from app.__main__ import build_parser as dashboard_parser
    from sacclf_core.cli import build_parser

    out = []

    def walk(name: str, parser: argparse.ArgumentParser) -> None:
        out.append((name, parser))
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, p in action.choices.items():
                    walk(f"{name} {sub}", p)

    walk("sacclf", build_parser())
    walk("sacclf-dashboard", dashboard_parser())
    return out


def cli_commands() -> list[Command]:
    """Every command and subcommand with its options, as argparse holds them."""
    out = []
    for name, parser in _parsers():
        fmt = argparse.HelpFormatter(name)
        options = []
        for a in parser._actions:
            if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            help_text = fmt._expand_help(a) if a.help else ""
            metavar = ""
            if a.choices is not None:
                metavar = "{" + ",".join(map(str, a.choices)) + "}"
            elif a.nargs != 0:
                metavar = str(a.metavar or (a.dest.upper() if a.option_strings else a.dest))
            default = "" if a.default in (None, argparse.SUPPRESS, False) or a.nargs == 0 else repr(a.default)
            options.append(Option(", ".join(a.option_strings) or a.dest, metavar, default, help_text))
        usage = parser.format_usage().removeprefix("usage: ").strip()
        out.append(Command(name, usage, parser.description or "", options))
    return out


def cli_reference_markdown() -> str:
    lines: list[str] = []
    for c in cli_commands():
        lines += [f"## `{c.name}`", "", c.description, "", "```text", re.sub(r"\s+", " ", c.usage), "```", ""]
        if c.options:
            lines += ["| option | value | default | what it does |", "|---|---|---|---|"]
            for o in c.options:
                lines.append(f"| `{o.flags}` | {f'`{o.metavar}`' if o.metavar else ''} | "
                             f"{f'`{o.default}`' if o.default else ''} | {_cell(o.help)} |")
            lines.append("")
    return "\n".join(lines)
