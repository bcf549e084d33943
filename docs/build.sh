#!/usr/bin/env bash
# The documentation job: build the site with every tutorial executed, warnings as errors.
#
#   docs/build.sh [OUT_DIR]        (default: docs/_build/html)
#
# sphinx-gallery runs every docs/tutorials/plot_*.py and renders it with its printed output
# and figures; a tutorial that raises, a warning of Sphinx or a tutorial page without output
# fails the job.  Several minutes on one core (LASIK and SMILE solve contact).  Environment:
#
#   PYTHON                            the interpreter with skcornea and its [docs] extras
#                                     (default: python)
#   SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM element size of the tutorials [mm] (default: each
#                                     script's own, 1.0; tests/test_docs.py uses 1.4)
#   SKCORNEA_TUTORIAL_OUT             where the tutorials write their result folders
#                                     (default: docs/_build/tutorial-output)
#   SKCORNEA_DOCS_TUTORIALS           a regular expression: execute only the matching
#                                     scripts (the output check is then skipped)
#
# The quick build without executing the tutorials is
#   python -m sphinx -W -b html -D plot_gallery=0 docs docs/_build/html
set -euo pipefail
docs="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$docs/_build/html}"
py="${PYTHON:-python}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"

# run_stale_examples: execute every script even where docs/auto_tutorials/ holds the output
# of an earlier build of the same script (sphinx-gallery skips those by their MD5)
"$py" -m sphinx -W --keep-going -b html -d "$out/../doctrees-executed" \
  -D sphinx_gallery_conf.run_stale_examples=True "$docs" "$out"

if [ -z "${SKCORNEA_DOCS_TUTORIALS:-}" ]; then
  missing=0
  for script in "$docs"/tutorials/plot_*.py; do
    page="$out/auto_tutorials/$(basename "$script" .py).html"
    if ! grep -q "sphx-glr-script-out" "$page" 2>/dev/null; then
      echo "docs/build.sh: $page has no executed output" >&2
      missing=1
    fi
  done
  [ "$missing" -eq 0 ] || exit 1
  echo "docs/build.sh: every tutorial executed; the site is in $out"
fi
