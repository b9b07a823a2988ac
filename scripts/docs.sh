#!/usr/bin/env bash
# Build the manual (docs/, mkdocs.yml) into site/ with warnings as errors, or serve it while you
# edit: `bash scripts/docs.sh serve` (http://127.0.0.1:8000). The dashboard screenshots it shows
# are taken by the browser tests; when they are missing or were taken at another commit, those
# tests run first (a few minutes). Needs the docs extra (scripts/setup.sh installs it).
set -euo pipefail
cd "$(dirname "$0")/.."
export NO_MKDOCS_2_WARNING=1  # Material's notice about MkDocs 2, not a warning about this site
if ! .venv/bin/python docs/_hooks/hooks.py >/dev/null; then
    echo "docs: taking the dashboard screenshots (the browser tests)"
    .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_dashboard_browser.py tests/test_dashboard_user_system.py
fi
if [ "${1:-build}" = serve ]; then
    exec .venv/bin/mkdocs serve --strict -a 127.0.0.1:8000
fi
.venv/bin/mkdocs build --strict
