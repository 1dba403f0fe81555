"""The tree passes ruff (ruff.toml: lines within 100 characters, pyflakes) and is ruff-formatted."""

import subprocess
import sys
from pathlib import Path

TOP = Path(__file__).resolve().parents[1]


def _ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args], cwd=TOP, capture_output=True, text=True, timeout=120
    )


def test_ruff_check_passes():
    r = _ruff("check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_format_leaves_the_tree_unchanged():
    r = _ruff("format", "--check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_check_sees_a_long_line(tmp_path):
    """The configuration is in force: a 101-character line in the tree's style is reported."""
    bad = tmp_path / "long.py"
    bad.write_text("x = " + repr("a" * 95) + "\n")
    r = _ruff("check", "--no-cache", "--config", str(TOP / "ruff.toml"), str(bad))
    assert r.returncode != 0 and "E501" in r.stdout, r.stdout + r.stderr
