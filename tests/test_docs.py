"""The documentation under docs/ builds with Sphinx, warnings as errors, and its generated pages say what the
code says: the options page is the table ``btfdist.config.OPTIONS``, the command-line reference is the click
group, the API reference documents the front door.

One build (a subprocess of this interpreter's ``sphinx``, into a temporary folder) serves every test here.
Skipped only where Sphinx is not installed; the ``test`` extra installs it with sphinx-click and myst-parser.
"""

from __future__ import annotations

import html
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("sphinx", reason="Sphinx is not installed (pip install -e '.[test]' installs it)")

DOCS = Path(__file__).parents[1] / "docs"


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    out = tmp_path_factory.mktemp("docs-html")
    result = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS),
                             str(out)], capture_output=True, text=True, timeout=600)
    return result, out


def page(build, name: str) -> str:
    result, out = build
    assert result.returncode == 0, f"the docs build failed (see test_the_docs_build_with_warnings_as_errors)"
    return (out / name).read_text()


def text(fragment: str) -> str:
    """The visible text of an HTML fragment, whitespace collapsed."""
    return " ".join(html.unescape(re.sub(r"<[^>]+>", "", fragment)).split())


def table_rows(document: str) -> list[list[str]]:
    return [[text(cell) for cell in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", row, re.S)]
            for row in re.findall(r"<tr[^>]*>(.*?)</tr>", document, re.S)]


def shown(value) -> str:
    """How the options page shows a default."""
    if value is None or isinstance(value, bool):
        return {None: "null", True: "true", False: "false"}[value]
    return str(value)


def test_the_docs_build_with_warnings_as_errors(build):
    result, out = build
    assert result.returncode == 0, (result.stdout + result.stderr)[-6000:]
    assert "WARNING" not in result.stderr and "ERROR" not in result.stderr, result.stderr[-6000:]
    assert (out / "index.html").is_file()


def test_the_options_page_is_the_table(build):
    from btfdist.config import OPTIONS

    rows = {(row[0], row[1]): row for row in table_rows(page(build, "options.html")) if len(row) == 7}
    iters = rows[("compress", "iters")]
    assert iters[2] == "int" and iters[3] == ">= 1" and iters[4] == "3" and iters[5] == "--iters", iters
    assert rows[("compress", "k")][5] == "-k, --components"
    for section, keys in OPTIONS.items():   # every key, with its default and help as the code has them
        for key, option in keys.items():
            row = rows[(section, key)]
            assert row[6] == " ".join(option.help.split()), (section, key)
            assert row[4] == shown(option.default), (section, key, row[4])
    assert len(rows) == sum(len(keys) for keys in OPTIONS.values()) + 1   # and the header


def test_the_cli_page_documents_compress_iters(build):
    document = page(build, "cli.html")
    assert re.search(r"btfdist\s*(<[^>]+>\s*)*compress(<[^>]+>\s*)*\s*(<[^>]+>\s*)*\[", document)   # its usage line
    entry = re.search(r'<dt[^>]*id="cmdoption-btfdist-compress-iters"[^>]*>(.*?)</dt>\s*<dd>(.*?)</dd>', document, re.S)
    assert entry, "btfdist compress --iters is not documented"
    assert "--iters" in text(entry.group(1))
    assert "Subspace iterations per block" in text(entry.group(2)) and "[3]" in text(entry.group(2))
    for command in ("synth", "evaluate", "decode", "show", "demo"):
        assert f'id="btfdist-{command}"' in document, command


def test_the_api_page_documents_the_front_door(build):
    document = page(build, "api/front.html")
    entry = re.search(r'<dt[^>]*id="btfdist.api.compress"[^>]*>(.*?)</dt>\s*<dd>(.*?)</dd>', document, re.S)
    assert entry, "btfdist.api.compress is not documented"
    assert "Compress a raw BTF" in text(entry.group(2))
    assert "Parameters" in text(entry.group(2)) and "source" in text(entry.group(2))   # numpydoc's sections
    assert 'id="btfdist.estimator.BlockPCA"' in document and 'id="btfdist.options.CompressOptions"' in document


def test_the_layout_page_holds_the_layer_rule(build):
    document = page(build, "layout.html")
    assert "tests/test_layers.py" in text(document)
    layers = {row[0]: row[1] for row in table_rows(document) if len(row) == 2}
    assert layers["btfdist.linalg"] == "nothing"   # the table read from the layer test
    assert "api" not in layers["btfdist.methods"].split(", ")


def _expand(path: str) -> list[str]:
    """``a.{json,md}`` -> ``a.json``, ``a.md`` (one brace group at most, as the pages write them)."""
    match = re.search(r"\{([^}]*)\}", path)
    if not match:
        return [path]
    return [path[:match.start()] + choice + path[match.end():] for choice in match.group(1).split(",")]


def test_every_repository_path_the_pages_name_exists():
    root = DOCS.parent
    named = set()
    for source in [*DOCS.rglob("*.md"), *DOCS.rglob("*.rst")]:
        named.update(re.findall(r"`((?:btfdist|docs|tests|jobs|configs|deploy|notebooks|benchmarks)/[^`\s]*)`",
                                source.read_text()))
    assert "tests/test_layers.py" in named
    missing = sorted(path for path in named if not all(list(root.glob(p.rstrip("/"))) for p in _expand(path)))
    assert not missing, f"the docs name paths that do not exist: {missing}"
