"""The README's Python example runs as a script, and a script without the `__main__` guard fails fast."""

import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

README = Path(__file__).parents[1] / "README.md"


def readme_python() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 1, "the README has one Python example"
    return blocks[0]


def test_the_readme_example_runs_as_a_script(tmp_path):
    script = tmp_path / "example.py"
    script.write_text(readme_python())
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "out.zarr" / "zarr.json").is_file()
    rmse, *_ = r.stdout.split()
    assert 0 < float(rmse) < 0.1


def test_a_script_without_the_main_guard_fails_fast_and_says_why(tmp_path):
    r = subprocess.run([sys.executable, "-m", "btfdist.cli", "synth", str(tmp_path / "raw.zarr"), "--size", "8"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent("""\
        import btfdist
        ds = btfdist.compress("raw.zarr", "out.zarr", k=2)
        print("compressed")
    """))
    start = time.monotonic()
    # Worker processes, which spawn by importing the script (a store this small would get in-process threads,
    # which need no guard).
    env = {**os.environ, "BTFDIST_CLUSTER__LOCAL_WORKERS": "processes"}
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env=env)
    assert r.returncode != 0
    assert time.monotonic() - start < 60
    assert 'if __name__ == "__main__":' in r.stderr and "RuntimeError" in r.stderr, r.stderr[-3000:]
    assert "compressed" not in r.stdout
    assert not (tmp_path / "out.zarr").exists()
