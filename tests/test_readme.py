"""The README's Python example runs as a script, a script without the `__main__` guard fails fast, the quick
start is the two commands CI runs, and every path and name the README gives exists."""

import importlib
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"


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
    from btfdist.synth.materials import write_synthetic

    write_synthetic(tmp_path / "raw.zarr", size=8)   # what `btfdist synth --size 8` writes; the script is the point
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


def test_the_quick_start_is_the_demo_and_the_command_ci_runs():
    block = re.search(r"## Quick start\n\n```bash\n(.*?)```", README.read_text(), re.S)
    assert block, "the README has a Quick start section with one bash block"
    commands = [line.split("#")[0].rstrip() for line in block.group(1).splitlines()]
    assert commands == ["pip install -e . && btfdist demo",
                        "pip install -e '.[test]' && python -m pytest -q -n auto --dist loadfile"]
    assert commands[1] in (ROOT / ".ci" / "run").read_text().splitlines()   # word for word


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def test_every_path_and_name_the_readme_gives_exists():
    text = README.read_text()
    links = [link.split("#")[0] for link in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in link]
    paths = re.findall(r"`((?:btfdist|docs|tests|jobs|configs|deploy|notebooks|benchmarks)/[^`\s]*)`", text)
    assert links and paths
    missing = sorted({p for p in links + paths if not (ROOT / p).exists()})
    assert not missing, f"the README names paths that do not exist: {missing}"
    names = set(re.findall(r"`(btfdist(?:\.\w+)+)`", text))
    assert "btfdist.config.OPTIONS" in names
    unknown = sorted(name for name in names if not _resolves(name))
    assert not unknown, f"the README names what btfdist does not have: {unknown}"
