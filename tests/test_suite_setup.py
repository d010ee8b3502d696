"""The test suite itself: the same Hypothesis examples everywhere, and the slow tests opt-in."""

import os
import subprocess
import sys
from pathlib import Path

from hypothesis import settings

from _suite import run_slow_tests

ROOT = Path(__file__).parents[1]


def test_hypothesis_runs_the_same_examples_with_or_without_ci():
    # Loaded by conftest whatever CI says: derandomized, and no example database that would replay one
    # machine's saved failures first.
    assert settings.default.derandomize is True
    assert settings.default.database is None


def test_slow_tests_run_with_runslow_or_on_ci():
    assert not run_slow_tests(False, {})
    assert not run_slow_tests(False, {"CI": ""}) and not run_slow_tests(False, {"CI": "false"})
    assert not run_slow_tests(False, {"CI": "0"})
    assert run_slow_tests(False, {"CI": "true"}) and run_slow_tests(False, {"CI": "1"})
    assert run_slow_tests(True, {})


def test_the_slow_test_is_skipped_by_default():
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                        "tests/test_api.py::test_out_of_core_store_four_times_a_workers_memory"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout
    assert "1 skipped" in r.stdout and "pass --runslow" in r.stdout, r.stdout


def test_ci_runs_the_readme_test_command_with_ci_set():
    run = (ROOT / ".ci" / "run").read_text()
    command = "pip install -e '.[test]' && python -m pytest -q -n auto --dist loadfile"
    assert command in run
    assert command in (ROOT / "README.md").read_text()
    assert 'export CI="${CI:-true}"' in run.split("pip install -e")[0]


def test_test_modules_never_import_each_other():
    """Shared test code lives in _helpers.py / _reference.py / _suite.py, never in another test module
    (importing one runs its module-level fixtures and collection twice, under two names)."""
    import ast

    offenders = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(ROOT)} imports {n}" for n in names
                          if n.split(".")[-1].startswith(("test_", "conftest")) or n.startswith("tests.")]
    assert not offenders, offenders
