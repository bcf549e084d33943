"""The documentation builds with warnings as errors (``sphinx-build -W -b html docs OUT``).

The build imports every documented module, renders the docstrings (numpy style, with their
math) and the CLI reference generated from ``skcornea.cli.build_parser()``; a broken
docstring, a dangling cross-reference or a page missing from the toctree fails it.

The tutorial pages (sphinx-gallery, ``docs/tutorials/``) are rendered without executing the
scripts (``-D plot_gallery=0``): ``tests/test_tutorials.py`` runs them.  The docs job,
``docs/build.sh``, builds the site with every tutorial executed; the slow test here runs it
(``pytest -m slow tests/test_docs.py``, several minutes).
"""

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _need_sphinx():
    if importlib.util.find_spec("sphinx") is None:
        pytest.skip("sphinx is not installed: pip install -e '.[docs]' (or '.[test]')")
    if not (DOCS / "conf.py").is_file():
        pytest.skip(f"no Sphinx project at {DOCS} (docs/ is not shipped with this install)")


def test_docs_build_without_warnings(tmp_path):
    _need_sphinx()
    out = tmp_path / "html"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
           "-D", "plot_gallery=0", "-d", str(tmp_path / "doctrees"), str(DOCS), str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (
        f"sphinx-build failed (exit {proc.returncode}):\n{proc.stderr[-8000:]}\n{proc.stdout[-2000:]}"
    )
    for page in ("index", "cli", "verification", "theory/hgo", "api/forms", "newcomer",
                 "auto_tutorials/index", "auto_tutorials/plot_02_prk"):
        assert (out / f"{page}.html").is_file(), f"{page}.html was not built"
    # the CLI reference is generated from the parser: its sub-commands must appear
    cli = (out / "cli.html").read_text(encoding="utf-8")
    assert "dome15" in cli and "simulate" in cli


def test_verification_figures_are_current():
    """The cohort figures of the verification page are those of the committed run's files."""
    gen = DOCS / "gen_verification.py"
    if not gen.is_file():
        pytest.skip(f"no {gen} (docs/ is not shipped with this install)")
    if not (DOCS.parent / "validation" / "cohort-default-mesh" / "report.json").is_file():
        pytest.skip("no validation/cohort-default-mesh/ in this checkout")
    for name in ("oracle_checks.txt", "dome15.txt", "cohort_default_mesh.inc"):
        assert (DOCS / "_generated" / name).is_file(), f"docs/_generated/{name} is missing"
    proc = subprocess.run([sys.executable, str(gen), "--check", "cohort"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


TUTORIAL_MM = "1.4"
"""Element size of the executed tutorials [mm]: the coarsest on which all of them run (LASIK's
flap contact does not settle on 1.5 mm, see tests/test_tutorials.py)."""


@pytest.mark.slow
def test_docs_job_executes_every_tutorial(tmp_path):
    """``docs/build.sh``: the site with every tutorial executed, warnings as errors."""
    _need_sphinx()
    if shutil.which("bash") is None:
        pytest.skip("docs/build.sh needs bash")
    out = tmp_path / "html"
    env = dict(os.environ, PYTHON=sys.executable, SKCORNEA_TUTORIAL_ELEMENT_SIZE_MM=TUTORIAL_MM,
               SKCORNEA_TUTORIAL_OUT=str(tmp_path / "tutorial-output"))
    env.pop("SKCORNEA_DOCS_TUTORIALS", None)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env.setdefault(var, "1")
    proc = subprocess.run(["bash", str(DOCS / "build.sh"), str(out)], capture_output=True,
                          text=True, env=env, timeout=3600)
    assert proc.returncode == 0, (
        f"docs/build.sh failed (exit {proc.returncode}):\n{proc.stderr[-8000:]}\n"
        f"{proc.stdout[-3000:]}")
    scripts = sorted((DOCS / "tutorials").glob("plot_*.py"))
    assert scripts
    for script in scripts:  # each page carries the script's printed output and a figure
        page = (out / "auto_tutorials" / f"{script.stem}.html").read_text(encoding="utf-8")
        assert "sphx-glr-script-out" in page, f"{script.name} was not executed"
        assert f"sphx_glr_{script.stem}_001.png" in page, f"{script.name} drew no figure"
    assert "every tutorial executed" in proc.stdout
