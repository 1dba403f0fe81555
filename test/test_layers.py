"""The package's layers: every import runs downward (core < instrument < scan < loop < recordings <
ident < ros < app), no module imports another's private names, there is no import cycle, and the
pure layers (core, instrument, scan, loop, ident) load neither rclpy nor matplotlib."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "piezo_scanner")
LAYERS = ["core", "instrument", "scan", "loop", "recordings", "ident", "ros", "app"]
PURE = ["core", "instrument", "scan", "loop", "ident"]


def modules() -> dict[str, str]:
    """piezo_scanner.<layer>[.<package>].<module> -> file, for every module of the layers."""
    out = {}
    for layer in LAYERS:
        for folder, dirs, files in os.walk(os.path.join(PKG, layer)):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            package = "piezo_scanner." + os.path.relpath(folder, PKG).replace(os.sep, ".")
            for name in sorted(files):
                if name.endswith(".py") and name != "__main__.py":
                    mod = package + ("" if name == "__init__.py" else "." + name[:-3])
                    out[mod] = os.path.join(folder, name)
    return out


def imports(path: str) -> list[tuple[str, list[str], int]]:
    """(module, names taken, line) of every import in a file, function-level ones included."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, (
                f"{path}:{node.lineno}: a relative import (the package imports absolutely)"
            )
            out.append((node.module or "", [a.name for a in node.names], node.lineno))
    return out


def layer_of(mod: str) -> str | None:
    parts = mod.split(".")
    return (
        parts[1] if len(parts) > 1 and parts[0] == "piezo_scanner" and parts[1] in LAYERS else None
    )


def test_every_module_is_in_a_layer():
    loose = [n for n in os.listdir(PKG) if n.endswith(".py") and n != "__init__.py"]
    assert loose == [], "modules outside the layers"


def test_imports_run_downward_and_take_no_private_names():
    bad = []
    for mod, path in modules().items():
        here = LAYERS.index(layer_of(mod))
        for target, names, line in imports(path):
            lay = layer_of(target)
            if lay is None:
                # `from piezo_scanner.<layer> import module`
                if target == "piezo_scanner" and any(n in LAYERS for n in names):
                    bad.append(f"{path}:{line}: imports a layer package as a whole")
                continue
            if LAYERS.index(lay) > here:
                bad.append(f"{path}:{line}: {layer_of(mod)} imports {target} (upward)")
            private = [n for n in names if n.startswith("_") and target != mod]
            if private:
                bad.append(f"{path}:{line}: takes private names {private} from {target}")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    graph = {}
    mods = modules()
    for mod, path in mods.items():
        deps = set()
        for target, names, _ in imports(path):
            for cand in [target] + [f"{target}.{n}" for n in names]:
                if cand in mods and cand != mod:
                    deps.add(cand)
        graph[mod] = deps
    seen, stack, cycles = set(), [], []

    def visit(m):
        if m in stack:
            cycles.append(stack[stack.index(m) :] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for d in sorted(graph[m]):
            visit(d)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("layer", PURE)
def test_pure_layers_load_neither_rclpy_nor_matplotlib(layer):
    """Each module of the layer, imported alone in a fresh interpreter."""
    mods = [m for m in modules() if layer_of(m) == layer]
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "    bad = sorted(k for k in sys.modules if k.split('.')[0] in ('rclpy', 'matplotlib'))\n"
        "    assert not bad, (m, bad[:3])\n"
        "print('ok')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


MAX_LINES = 700  # a module longer than this holds more than one idea


def test_no_module_of_the_package_is_over_700_lines():
    long = {}
    for dirpath, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                with open(path) as fh:
                    n = sum(1 for _ in fh)
                if n > MAX_LINES:
                    long[os.path.relpath(path, ROOT)] = n
    assert not long, f"modules over {MAX_LINES} lines: {long}"
