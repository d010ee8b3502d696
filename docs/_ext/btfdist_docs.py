"""Sphinx directives that build btfdist's reference pages from the code, so that they cannot drift.

``.. btfdist-options::``
    The table of every option (:data:`btfdist.config.OPTIONS`): section, key, type, range or choices,
    default, the flag of ``btfdist compress`` where there is one, and help. One row per key, each with the
    anchor ``option-SECTION-KEY``.
``.. btfdist-presets::``
    The presets of ``--preset`` (:data:`btfdist.options.PRESETS`) and the options each sets.
``.. btfdist-layers:: ../tests/test_layers.py``
    The layer table that test holds (its ``LEAVES`` and ``ALLOWED``, read from the file, not copied): each
    part of the package and the parts it may import.
``.. btfdist-module-list::``
    Every public module with the first sentence of its docstring.
``.. btfdist-modules:: btfdist.linalg``
    The API reference of a module and of every public module below it (names without a leading ``_``):
    the module's docstring, then each function and class it defines and exports (its ``__all__``, else its
    public names), classes with their public methods. The same walk as ``tests/test_docstrings.py``, so what
    is documented here is what numpydoc validates there. ``:no-walk:`` documents the module alone.

The directives that write reStructuredText (the presets, the module list, the API reference) are used
from rst pages or, in a Markdown page, inside an ``{eval-rst}`` block.

At the end of reading, a public module that no ``btfdist-modules`` directive documented is a warning (an
error under ``-W``): a new module cannot be left out of the API reference.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import re

from docutils import nodes
from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles

logger = logging.getLogger(__name__)


def public_modules(root: str = "btfdist") -> list[str]:
    """``root`` and every module below it whose dotted name has no part starting with ``_``."""
    package = importlib.import_module(root)
    names = [root]
    if hasattr(package, "__path__"):
        for info in pkgutil.walk_packages(package.__path__, f"{root}."):
            if not any(part.startswith("_") for part in info.name.split(".")):
                names.append(info.name)
    return names


def public_objects(name: str) -> list[tuple[str, object]]:
    """The functions and classes module ``name`` defines and exports, in its ``__all__`` order."""
    module = importlib.import_module(name)
    exported = getattr(module, "__all__", None)
    if exported is None:
        exported = [n for n in vars(module) if not n.startswith("_")]
    found = []
    for attr in exported:
        obj = getattr(module, attr, None)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == name:
            found.append((attr, obj))
    return found


def documented_data(name: str) -> list[tuple[str, bool]]:
    """Module-level names of module ``name`` with a ``#:`` doc comment, each with whether its value is short
    enough to show."""
    from sphinx.pycode import ModuleAnalyzer

    module = importlib.import_module(name)
    exported = getattr(module, "__all__", None)
    found = []
    for (namespace, attr), _ in ModuleAnalyzer.for_module(name).find_attr_docs().items():
        if namespace or attr.startswith("_") or (exported is not None and attr not in exported):
            continue
        found.append((attr, len(repr(getattr(module, attr, None))) <= 60))
    return found


def _text(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _accepted(option) -> str:
    """Range or choices of an option, in words."""
    if option.choices:
        return ", ".join(option.choices)
    low = high = ""
    if option.minimum is not None:
        low = f"{'>' if option.exclusive else '>='} {option.minimum:g}"
    if option.maximum is not None:
        high = f"{'<' if option.maximum_exclusive else '<='} {option.maximum:g}"
    return " and ".join(part for part in (low, high) if part)


def _table(header: list[str], rows: list[tuple[list[str], str | None]], widths: list[int]) -> nodes.table:
    table = nodes.table(classes=["btfdist-table"])
    group = nodes.tgroup(cols=len(header))
    table += group
    for width in widths:
        group += nodes.colspec(colwidth=width)
    head = nodes.thead()
    group += head
    head += _row(header)
    body = nodes.tbody()
    group += body
    for cells, anchor in rows:
        row = _row(cells)
        if anchor:
            row["ids"].append(anchor)
        body += row
    return table


def _row(cells: list[str]) -> nodes.row:
    row = nodes.row()
    for cell in cells:
        entry = nodes.entry()
        entry += nodes.paragraph(text=cell)
        row += entry
    return row


def _declare(dotted: str, summary: str, directive: SphinxDirective) -> list[nodes.Node]:
    """A ``py:data`` entry for ``dotted`` (so that references to it link here), with one line of text."""
    container = nodes.container()
    lines = [f".. py:data:: {dotted}", "", f"   {summary}", ""]
    directive.state.nested_parse(StringList(lines, source=f"<{dotted}>"), directive.content_offset, container)
    return container.children


class OptionsTable(SphinxDirective):
    """``.. btfdist-options::``: every key of :data:`btfdist.config.OPTIONS`."""

    has_content = False

    def run(self):
        import click

        from btfdist.cli import main
        from btfdist.config import OPTIONS

        # The flags of `btfdist compress`, whose options are generated from the table (the cluster ones too).
        flags = {param.name: ", ".join(param.opts + param.secondary_opts)
                 for param in main.commands["compress"].params if isinstance(param, click.Option)}
        rows = []
        for section, keys in OPTIONS.items():
            for key, option in keys.items():
                flag = flags.get(key.replace("-", "_"), "") if section in ("compress", "cluster") else ""
                rows.append(([section, key, option.describe(), _accepted(option), _text(option.default), flag,
                              option.help], nodes.make_id(f"option-{section}-{key}")))
        header = ["section", "key", "type", "range / choices", "default", "command line", "help"]
        return [*_declare("btfdist.config.OPTIONS", "The table of every option: one row below per key.", self),
                _table(header, rows, [8, 12, 10, 12, 8, 12, 38])]


class PresetsTable(SphinxDirective):
    """``.. btfdist-presets::``: :data:`btfdist.options.PRESETS`."""

    has_content = False

    def run(self):
        from btfdist.options import PRESETS

        keys = sorted({key for values in PRESETS.values() for key in values})
        rows = [([name, *(_text(values.get(key)) for key in keys)], nodes.make_id(f"preset-{name}"))
                for name, values in PRESETS.items()]
        return [*_declare("btfdist.options.PRESETS", "The presets and the options each sets: one row below "
                          "per preset.", self), _table(["preset", *keys], rows, [10] + [10] * len(keys))]


class ModulesReference(SphinxDirective):
    """``.. btfdist-modules:: NAME``: the API reference of a module and the public modules below it."""

    required_arguments = 1
    option_spec = {"no-walk": directives.flag}

    def run(self):
        root = self.arguments[0]
        names = [root] if "no-walk" in self.options else public_modules(root)
        documented = self.env.domaindata.setdefault("btfdist_docs", {}).setdefault("modules", {})
        lines = []
        for name in names:
            documented[name] = self.env.docname
            lines += [name, "-" * len(name), "", f".. automodule:: {name}", ""]
            for attr, short in documented_data(name):
                lines += [f".. autodata:: {name}.{attr}"] + ([] if short else ["   :no-value:"]) + [""]
            for attr, obj in public_objects(name):
                if inspect.isclass(obj):
                    lines += [f".. autoclass:: {name}.{attr}", "   :members:", "", ""]
                else:
                    lines += [f".. autofunction:: {name}.{attr}", ""]
        container = nodes.container()
        nested_parse_with_titles(self.state, StringList(lines, source=f"<btfdist-modules {root}>"), container)
        return container.children


class LayersTable(SphinxDirective):
    """``.. btfdist-layers:: PATH``: the parts of the package and what each may import, from the layer test."""

    required_arguments = 1

    def run(self):
        path = (self.env.srcdir / self.arguments[0]).resolve()
        self.env.note_dependency(str(path))
        if not path.is_file():
            logger.warning("btfdist-layers: %s does not exist (the layer test moved? give its new path)", path,
                           location=(self.env.docname, self.lineno))
            return []
        found = {}
        for node in ast.parse(path.read_text()).body:
            targets = node.targets if isinstance(node, ast.Assign) else []
            for target in targets:
                if isinstance(target, ast.Name) and target.id in ("LEAVES", "ALLOWED"):
                    found[target.id] = ast.literal_eval(node.value)
        if set(found) != {"LEAVES", "ALLOWED"}:
            logger.warning("btfdist-layers: %s defines no LEAVES and ALLOWED literals", path,
                           location=(self.env.docname, self.lineno))
            return []
        leaves = ", ".join(sorted(found["LEAVES"]))
        rows = [([f"btfdist.{part}" if part != "__main__" else "btfdist.__main__",
                  ", ".join(sorted(allowed)) or "nothing"], None) for part, allowed in found["ALLOWED"].items()]
        rows.insert(0, ([f"{leaves} (the leaves)", "nothing"], None))
        return [_table(["part", f"may import (besides itself and the leaves: {leaves})"], rows, [20, 60])]


_ROLE = re.compile(r":[a-z]+:`~?\.?([^`]+)`")


def _summary(name: str) -> str:
    """The first sentence of a module's docstring, roles turned into literals ("" without a docstring)."""
    doc = inspect.getdoc(importlib.import_module(name))
    if not doc:
        return ""
    paragraph = " ".join(doc.split("\n\n")[0].split())
    match = re.match(r"(.+?\.)(\s|$)", paragraph)
    sentence = match.group(1) if match else paragraph + "."
    return _ROLE.sub(lambda m: f"``{m.group(1)}``", sentence)


class ModuleList(SphinxDirective):
    """``.. btfdist-module-list::``: every public module and the first sentence of its docstring."""

    has_content = False

    def run(self):
        lines = []
        for name in public_modules("btfdist"):
            summary = _summary(name)
            lines.append(f"- :mod:`{name}`" + (f": {summary}" if summary else ""))
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source="<btfdist-module-list>"), self.content_offset, container)
        return container.children


def _lookup(dotted: str):
    """The object a dotted name of btfdist names (a module, or an attribute path below one), else None."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr, None)
            if obj is None:
                return None
        return obj
    return None


def _resolve_reexport(app, env, node, contnode):
    """Link a re-exported name (``btfdist.compress``, ``btfdist.linalg.merge``) to where it is documented,
    the module that defines it. In the guides (outside ``api/``), a reference to a btfdist name that does
    not resolve is a warning: the name moved or never existed."""
    target = node.get("reftarget", "")
    if node.get("refdomain") != "py" or not target.startswith("btfdist"):
        return None
    obj = _lookup(target)
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if module and qualname and f"{module}.{qualname}" != target:
        resolved = env.get_domain("py").resolve_xref(env, node["refdoc"], app.builder, node["reftype"],
                                                     f"{module}.{qualname}", node, contnode)
        if resolved is not None:
            return resolved
    if not node["refdoc"].startswith("api/"):
        logger.warning("%s %s is not documented anywhere (a name that moved?)", node["reftype"], target,
                       location=node)
    return None


def _forget(app, env, docname):
    modules = env.domaindata.get("btfdist_docs", {}).get("modules", {})
    for name in [n for n, doc in modules.items() if doc == docname]:
        del modules[name]


def _merge(app, env, docnames, other):
    env.domaindata.setdefault("btfdist_docs", {}).setdefault("modules", {}).update(
        other.domaindata.get("btfdist_docs", {}).get("modules", {}))


def _check_complete(app, env):
    documented = env.domaindata.get("btfdist_docs", {}).get("modules", {})
    missing = [name for name in public_modules("btfdist") if name not in documented]
    if missing:
        logger.warning("public modules missing from the API reference (add a btfdist-modules directive): %s",
                       ", ".join(missing))


def setup(app):
    app.add_directive("btfdist-options", OptionsTable)
    app.add_directive("btfdist-presets", PresetsTable)
    app.add_directive("btfdist-modules", ModulesReference)
    app.add_directive("btfdist-layers", LayersTable)
    app.add_directive("btfdist-module-list", ModuleList)
    app.connect("env-purge-doc", _forget)
    app.connect("env-merge-info", _merge)
    app.connect("env-check-consistency", _check_complete)
    app.connect("missing-reference", _resolve_reexport)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True, "env_version": 1}

