#!/usr/bin/env bash
# Build the docs site (docs/site, Sphinx + MyST + furo) into docs/_build/html, offline, warnings as errors.
# Usage: bash scripts/docs.sh [extra sphinx-build options]; then open docs/_build/html/index.html.
#
# Links inside the site are checked by this build itself, not by `sphinx-build -b linkcheck` (which would try
# the network the build must not need): under -W, MyST reports a link to a missing page, heading anchor
# (myst_heading_anchors) or file as a myst.xref_missing warning, and nitpicky mode reports a Python
# cross-reference to a marvl_envs name that does not exist (docs/site/conf.py). -E rebuilds from scratch, so
# every warning is reported on every run, not only those of the pages that changed.
set -euo pipefail
cd "$(dirname "$0")/.."
SPHINX_BUILD=${SPHINX_BUILD:-.venv/bin/sphinx-build}
rm -rf docs/_build/html  # no page of an earlier build left behind
"$SPHINX_BUILD" -E -W --keep-going -q -b html docs/site docs/_build/html "$@"
echo "docs: docs/_build/html/index.html"
