"""MkDocs hooks of the manual (``mkdocs.yml``: ``hooks``).

- The markers ``<!-- reference:config -->`` and ``<!-- reference:cli -->`` in a page are replaced
  by the references that :mod:`reference` generates from the code at build time.
- A page may link to any file of the repository by its relative path, as it would on a code
  host (``../benchmarks/results/filter.md``, ``../sacclf_core/safety/qp.py``): the file is added to
  the site at its repository path and the link is rewritten to it; a link to a directory becomes
  its path in code (a site has no directory listings); a link to a file that does not exist stays
  as it is, and the strict build fails on it.
- Maths, ``$$ ... $$`` on lines of its own and ``\\( ... \\)`` inline (outside code), is turned into
  MathML at build time (latex2mathml), which browsers render without a script or a network.
- The dashboard screenshots (``docs/images/screenshots/``) are written by the browser tests
  (``tests/_screens.py``); the build warns (an error under ``--strict``) when one a page shows is
  missing or was taken at another commit.
"""

from __future__ import annotations

import json
import logging
import posixpath
import re
import subprocess
import sys
from pathlib import Path

from mkdocs.structure.files import File

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
DOCS = ROOT / "docs"
SCREENSHOTS = DOCS / "images" / "screenshots"
sys.path.insert(0, str(HERE))

import reference  # noqa: E402

log = logging.getLogger("mkdocs.hooks.sacclf")

MARKERS = {"<!-- reference:config -->": reference.config_reference_markdown,
           "<!-- reference:cli -->": reference.cli_reference_markdown}
LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s#]+)(#[^)\s]*)?((?:\s+\"[^\"]*\")?\))")


def _repo_path(abs_path: str) -> str:
    return Path(abs_path).resolve().relative_to(ROOT).as_posix()


def _virtual(repo_path: str) -> str:
    """Where a repository file sits in the site's tree (``docs/x`` -> ``x``; others keep their path)."""
    return repo_path.removeprefix("docs/")


def _outside_fences(text: str):
    """(is_code, chunk) pieces of ``text``, split at fenced code blocks."""
    parts = re.split(r"(^```.*?^```[^\n]*$|^~~~.*?^~~~[^\n]*$)", text, flags=re.MULTILINE | re.DOTALL)
    for i, part in enumerate(parts):
        yield i % 2 == 1, part


def _target(page_repo: str, link: str) -> str | None:
    """The repository path a relative link of the page at ``page_repo`` points to (None: not a file link)."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", link) or link.startswith("/"):
        return None
    return posixpath.normpath(posixpath.join(posixpath.dirname(page_repo), link))


def on_files(files, config):
    """Add the repository files the pages link to (and those the added pages link to)."""
    present = {f.src_uri for f in files}
    queue = [f for f in files if f.src_uri.endswith(".md")]
    while queue:
        f = queue.pop()
        page_repo = _repo_path(f.abs_src_path)
        for code, chunk in _outside_fences(Path(f.abs_src_path).read_text()):
            if code:
                continue
            for m in LINK.finditer(chunk):
                target = _target(page_repo, m.group(2))
                if target is None or target.startswith(("docs/", "..")) or not (ROOT / target).is_file():
                    continue
                if target in present:
                    continue
                new = File(target, str(ROOT), config["site_dir"], config["use_directory_urls"])
                files.append(new)
                present.add(target)
                if target.endswith(".md"):
                    queue.append(new)
    return files


def on_page_markdown(markdown, page, config, files):
    for marker, make in MARKERS.items():
        if marker in markdown:
            markdown = markdown.replace(marker, make())
    page_repo = _repo_path(page.file.abs_src_path)
    here = posixpath.dirname(_virtual(page_repo))
    _check_screenshots(page_repo, markdown)

    def rewrite(m: re.Match[str]) -> str:
        target = _target(page_repo, m.group(2))
        if target is None or not (ROOT / target).exists():
            return m.group(0)
        if (ROOT / target).is_dir():  # the site lists no directories: the path, as code
            return f"`{target.removeprefix('docs/')}`" if not m.group(1).startswith("!") else m.group(0)
        new = posixpath.relpath(_virtual(target), here or ".")
        return f"{m.group(1)}{new}{m.group(3) or ''}{m.group(4)}"

    return "".join(chunk if code else _math(LINK.sub(rewrite, chunk)) for code, chunk in _outside_fences(markdown))


DISPLAY = re.compile(r"^\$\$\n?(.+?)\n?\$\$$", re.MULTILINE | re.DOTALL)
INLINE = re.compile(r"\\\((.+?)\\\)")
CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")


def _math(text: str) -> str:
    """LaTeX maths of ``text`` (outside inline code) as MathML."""
    from latex2mathml.converter import convert

    text = DISPLAY.sub(lambda m: '\n<div class="math">' + convert(m.group(1).strip(), display="block")
                       + "</div>\n", text)

    def inline(m: re.Match[str]) -> str:  # in a span, so that a paragraph may start with maths
        return f'<span class="math">{convert(m.group(1).strip())}</span>'

    out, last = [], 0
    for m in CODE_SPAN.finditer(text):
        out.append(INLINE.sub(inline, text[last:m.start()]))
        out.append(m.group(0))
        last = m.end()
    out.append(INLINE.sub(inline, text[last:]))
    return "".join(out)


def _head() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _screenshot_problems(page_repo: str, markdown: str) -> list[str]:
    """What is wrong with the screenshots ``markdown`` shows: missing, or not taken at this commit."""
    try:
        taken = json.loads((SCREENSHOTS / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        taken = {}
    head = _head()
    out = []
    for m in re.finditer(r"!\[[^\]]*\]\((?:\.\./)*images/screenshots/([\w.-]+)\.png\)", markdown):
        name = m.group(1)
        where = f"{page_repo}: screenshot {name}.png"
        if not (SCREENSHOTS / f"{name}.png").is_file():
            out.append(f"{where} is missing: the browser tests write it (scripts/docs.sh runs them)")
        elif head is not None and taken.get(name, {}).get("commit") != head:
            out.append(f"{where} was taken at commit {taken.get(name, {}).get('commit')}, not at {head}: run the "
                       "browser tests again (scripts/docs.sh does)")
    return out


def _check_screenshots(page_repo: str, markdown: str) -> None:
    """Warn (an error under ``--strict``) for each problem of the page's screenshots."""
    for problem in _screenshot_problems(page_repo, markdown):
        log.warning("%s", problem)


def stale_screenshots() -> list[str]:
    """The problems of every screenshot the manual's pages show."""
    return [p for page in sorted(DOCS.rglob("*.md")) if "_hooks" not in page.parts
            for p in _screenshot_problems(_repo_path(str(page)), page.read_text())]


if __name__ == "__main__":  # scripts/docs.sh: are the screenshots those of this commit?
    problems = stale_screenshots()
    print("\n".join(problems) or "the screenshots are those of this commit")
    sys.exit(1 if problems else 0)
