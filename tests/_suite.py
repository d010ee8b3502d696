"""Options of the test suite itself (read by conftest.py, tested by test_suite_setup.py)."""

import os


def run_slow_tests(runslow: bool, environ=os.environ) -> bool:
    """Whether tests marked ``slow`` run: with ``--runslow``, or when the ``CI`` variable is set to anything
    but an empty, ``0``, ``false`` or ``no`` value (CI services set ``CI=true``; so does ``.ci/run``)."""
    return runslow or environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
