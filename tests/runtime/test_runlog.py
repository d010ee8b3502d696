"""The run log (:class:`btfdist.runtime.runlog.RunLog`) in a shared temporary folder: created anew, private,
never through a symbolic link planted under its name (issue 19 item 14)."""

import logging
import os
import stat
import sys

import pytest

from btfdist.runtime.runlog import RunLog


@pytest.fixture
def terminal_logger():
    """A logger writing to standard error, as distributed's are: a RunLog moves it to its file."""
    logger = logging.getLogger("distributed.btfdist-runlog-test")
    handler = logging.StreamHandler(sys.stderr)
    logger.addHandler(handler)
    logger.propagate = False
    yield logger
    logger.removeHandler(handler)


def test_a_planted_link_is_not_followed(tmp_path, terminal_logger):
    shared, victim = tmp_path / "tmp", tmp_path / "victim.txt"
    shared.mkdir()
    victim.write_text("the victim's data\n")
    log = RunLog(folder=shared)
    planted = log.path
    os.symlink(victim, planted)   # another user's link, under the name this run will use
    with pytest.raises(ValueError), log:
        terminal_logger.warning("a record of the run")
        raise ValueError("failed")
    assert victim.read_text() == "the victim's data\n"   # neither written nor truncated
    assert planted.is_symlink() and os.readlink(planted) == str(victim)   # left as it was
    assert log.path != planted and log.path.parent == shared and log.path.name.startswith(planted.stem)
    assert not log.path.is_symlink() and "a record of the run" in log.path.read_text()
    assert log.hint() == f" (log: {log.path})"


def test_the_log_is_private_and_a_taken_name_is_not_reused(tmp_path, terminal_logger):
    log = RunLog(folder=tmp_path)
    taken = log.path
    taken.write_text("an earlier file\n")   # e.g. another run's of the same second and pid
    with pytest.raises(ValueError), log:
        terminal_logger.warning("a record")
        raise ValueError("failed")
    assert taken.read_text() == "an earlier file\n" and log.path != taken
    assert stat.S_IMODE(log.path.stat().st_mode) == 0o600
    with RunLog(folder=tmp_path) as ok:
        assert stat.S_IMODE(ok.path.stat().st_mode) == 0o600   # created on entry, before any record
    assert not ok.path.exists()   # a run that succeeded leaves no log
