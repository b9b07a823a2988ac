#!/usr/bin/env bash
# Build the manual (docs/, mkdocs.yml) into site/ with warnings as errors, or serve it while you
# edit: `bash scripts/docs.sh serve` (http://127.0.0.1:8000, warnings shown, not fatal). The
# dashboard screenshots it shows are taken by the browser tests; a build whose screenshots are
# missing or of another commit runs those tests first (a few minutes). Needs the docs extra
# (scripts/setup.sh installs it).
set -euo pipefail
cd "$(dirname "$0")/.."
export NO_MKDOCS_2_WARNING=1  # Material's notice about MkDocs 2, not a warning about this site
screenshots() {
    echo "docs: taking the dashboard screenshots (the browser tests)"
    .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_dashboard_browser.py tests/test_dashboard_user_system.py tests/test_dashboard_model.py
}
if [ "${1:-build}" = serve ]; then
    [ -f docs/images/screenshots/manifest.json ] || screenshots
    exec .venv/bin/mkdocs serve -a 127.0.0.1:8000
fi
.venv/bin/python docs/_hooks/hooks.py >/dev/null || screenshots
.venv/bin/mkdocs build --strict
