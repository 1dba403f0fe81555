"""Every public definition of plant, the MCAP writer and readers, cli and report has a docstring.

Public: a function, class, method or property whose name has no leading underscore, at module level
or in a public class (the `cmd_*` handlers of the CLI among them). Parsed with ast: nothing is
imported.
"""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULES = [
    "piezo_scanner/core/plant.py",
    "piezo_scanner/recordings/ros2_profile.py",
    "piezo_scanner/recordings/mcap_writer.py",
    "piezo_scanner/recordings/mcap_reader.py",
    "piezo_scanner/app/cli/__init__.py",
    "piezo_scanner/app/cli/common.py",
    "piezo_scanner/app/cli/design.py",
    "piezo_scanner/app/cli/run.py",
    "piezo_scanner/app/cli/recordings.py",
    "piezo_scanner/app/cli/lab.py",
    "piezo_scanner/app/report.py",
]


def public_definitions(path: str) -> list[tuple[str, ast.AST]]:
    """(qualified name, node) of the public functions, classes and methods of a module."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    out = []

    def walk(node, prefix):
        for n in ast.iter_child_nodes(node):
            if isinstance(
                n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
            ) and not n.name.startswith("_"):
                out.append((prefix + n.name, n))
                if isinstance(n, ast.ClassDef):
                    walk(n, prefix + n.name + ".")

    walk(tree, "")
    return out


@pytest.mark.parametrize("module", MODULES)
def test_public_definitions_have_docstrings(module):
    defs = public_definitions(os.path.join(ROOT, module))
    assert defs, f"{module}: no public definitions found"
    missing = [
        f"{module}:{n.lineno} {name}"
        for name, n in defs
        if not (ast.get_docstring(n) or "").strip()
    ]
    assert not missing, "public definitions without a docstring:\n" + "\n".join(missing)


def test_the_cli_handlers_are_checked():
    names = {
        name
        for module in MODULES
        if "/app/cli/" in module
        for name, _ in public_definitions(os.path.join(ROOT, module))
    }
    assert {"main", "build_parser", "cmd_design", "cmd_run", "cmd_image"} <= names
