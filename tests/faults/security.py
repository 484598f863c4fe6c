"""A source scan for unsafe loading and dynamic code (issue #7, "Security").

:func:`findings` parses each file (``ast``: comments and strings do not count, aliases do) and
reports: imports of pickle-based serialisers (pickle, cPickle, _pickle, dill, cloudpickle,
jsonpickle, shelve, marshal, joblib); ``torch.load`` without ``weights_only=True``;
``torch.jit.load``; ``numpy.load`` with ``allow_pickle`` anything but False; ``pandas.read_pickle``;
``yaml.load`` / ``yaml.load_all`` without ``Loader=SafeLoader`` (or ``CSafeLoader``),
``yaml.unsafe_load``, ``yaml.full_load``; and calls of the builtins ``eval`` and ``exec``.

:data:`ALLOWED` lists the exceptions, each with its reason; a new one fails the scan until it is
reviewed and added there.
"""

from __future__ import annotations

import ast
from pathlib import Path

PICKLERS = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "jsonpickle", "shelve", "marshal", "joblib"}
SAFE_LOADERS = {"SafeLoader", "CSafeLoader"}
PACKAGES = ("activevla_core", "activevla_ros", "sim_bridge", "benchmarks")

# (path relative to the repository, enclosing function, what): why it is acceptable.
ALLOWED: dict[tuple[str, str, str], str] = {
    ("activevla_ros/runtime/dds/codec.py", "__init__", "exec"):
        "the CDR codec compiles straight-line code generated from the bundled ROS 2 Jazzy message "
        "definitions (rosbags' typestore), never from received data; field names must be identifiers "
        "and bounds integers before they reach the source (Codec._field)",
}


def _dotted(node: ast.AST, aliases: dict[str, str]) -> str | None:
    """``np.load`` -> ``numpy.load`` through the file's imports; None for anything but names."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    parts.append(aliases.get(node.id, node.id))
    return ".".join(reversed(parts))


def _keyword(call: ast.Call, name: str):
    return next((k.value for k in call.keywords if k.arg == name), None)


def _constant(node, value) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def _loader_is_safe(node) -> bool:
    return node is not None and (isinstance(node, ast.Attribute) and node.attr in SAFE_LOADERS
                                 or isinstance(node, ast.Name) and node.id in SAFE_LOADERS)


class _Scanner(ast.NodeVisitor):
    def __init__(self):
        self.aliases: dict[str, str] = {}
        self.found: list[tuple[int, str, str]] = []  # (line, function, what)
        self.function = "<module>"

    def _report(self, node, what: str) -> None:
        self.found.append((node.lineno, self.function, what))

    def visit_FunctionDef(self, node) -> None:
        outer, self.function = self.function, node.name
        self.generic_visit(node)
        self.function = outer

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            self.aliases[(a.asname or a.name).split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
            if a.name.split(".")[0] in PICKLERS:
                self._report(node, f"import {a.name}")

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        module = node.module or ""
        if module.split(".")[0] in PICKLERS:
            self._report(node, f"from {module} import ...")
        for a in node.names:
            self.aliases[a.asname or a.name] = f"{module}.{a.name}"

    def visit_Call(self, node: ast.Call) -> None:
        name = _dotted(node.func, self.aliases)
        if isinstance(node.func, ast.Name) and node.func.id in ("eval", "exec") and node.func.id not in self.aliases:
            self._report(node, node.func.id)
        elif name == "torch.load" and not _constant(_keyword(node, "weights_only"), True):
            self._report(node, "torch.load without weights_only=True")
        elif name == "torch.jit.load":
            self._report(node, "torch.jit.load")
        elif name == "numpy.load" and _keyword(node, "allow_pickle") is not None \
                and not _constant(_keyword(node, "allow_pickle"), False):
            self._report(node, "numpy.load with allow_pickle")
        elif name == "pandas.read_pickle":
            self._report(node, "pandas.read_pickle")
        elif name in ("yaml.load", "yaml.load_all"):
            loader = _keyword(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if not _loader_is_safe(loader):
                self._report(node, f"{name} without Loader=SafeLoader")
        elif name in ("yaml.unsafe_load", "yaml.full_load", "yaml.unsafe_load_all", "yaml.full_load_all"):
            self._report(node, name)
        self.generic_visit(node)


def scan_source(source: str, filename: str = "<source>") -> list[tuple[int, str, str]]:
    """(line, enclosing function, what) of every unsafe construct in ``source``."""
    scanner = _Scanner()
    scanner.visit(ast.parse(source, filename))
    return scanner.found


def findings(repo: Path, packages=PACKAGES) -> tuple[list[str], list[str]]:
    """(problems, allowed) over every .py file of ``packages``: ``path:line (function): what``."""
    problems, allowed = [], []
    for package in packages:
        for f in sorted((repo / package).rglob("*.py")):
            rel = f.relative_to(repo).as_posix()
            for line, function, what in scan_source(f.read_text(encoding="utf-8"), rel):
                entry = f"{rel}:{line} ({function}): {what}"
                (allowed if (rel, function, what) in ALLOWED else problems).append(entry)
    return problems, allowed
