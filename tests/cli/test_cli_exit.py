"""How the ``btfdist`` process ends after a command that succeeded: its threads are joined and its exit handlers
run (distributed's, zarr's, logging's, a caller's), then the interpreter's teardown is skipped
(btfdist.cli.group._leave)."""

import subprocess
import sys

import zarr

from btfdist.cli.group import main

# A process that registers an exit handler before the command runs, as distributed, zarr and logging do.
SCRIPT = """
import atexit, logging, os, sys, threading, time
marker, log_file, out = sys.argv[1:4]
from btfdist.cli import main   # its imports register their exit handlers first: this one runs before them
# a thread that is not a daemon, still working when the command ends (the output appears once it is committed):
# an ordinary exit joins it before the exit handlers run
def late_work():
    deadline = time.monotonic() + 5   # a failing command writes nothing
    while not os.path.exists(out) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(1.0)
    open(marker + ".thread", "w").write("done")
threading.Thread(target=late_work).start()
log = logging.getLogger("exit-test"); log.addHandler(logging.FileHandler(log_file)); log.setLevel(logging.INFO)
atexit.register(lambda: open(marker, "w").write("ran" if os.path.exists(marker + ".thread") else "ran too early"))
log.info("logged before the command")
sys.argv = ["btfdist", "synth", "--size", "4", out]
main()
"""


def test_a_command_that_succeeds_runs_the_exit_handlers_and_exits_0(tmp_path):
    marker, log, out = tmp_path / "handler", tmp_path / "log.txt", tmp_path / "small.zarr"
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(marker), str(log), str(out)], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert marker.read_text() == "ran"                             # the exit handlers ran, after the thread
    assert (tmp_path / "handler.thread").read_text() == "done"     # was joined
    assert log.read_text() == "logged before the command\n"       # and logging's flushed its file
    assert "wrote" in r.stdout or "wrote" in r.stderr               # what the command printed came out
    assert zarr.open_group(str(out), mode="r")["btf"].shape[-2:] == (4, 4)


def test_a_failing_command_exits_the_ordinary_way(tmp_path):
    marker = tmp_path / "handler"
    r = subprocess.run([sys.executable, "-c", SCRIPT.replace('"--size", "4"', '"--size", "0"'), str(marker),
                        str(tmp_path / "log.txt"), str(tmp_path / "small.zarr")], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    assert marker.read_text() == "ran"


def test_a_caller_that_passes_arguments_gets_system_exit_not_the_end_of_its_process(tmp_path):
    # Tests and scripts call main([...]): the teardown skip is only for the process's own command line.
    try:
        main(["synth", "--size", "4", str(tmp_path / "small.zarr")])
    except SystemExit as stop:
        assert stop.code == 0
    else:
        raise AssertionError("main() returned without SystemExit")
    assert (tmp_path / "small.zarr" / "zarr.json").is_file()
