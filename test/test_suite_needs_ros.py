"""The suite fails, not skips, where rclpy cannot be imported."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_without_rclpy_the_suite_exits_nonzero_naming_what_is_missing(tmp_path):
    (tmp_path / "rclpy.py").write_text("raise ImportError('no rclpy here')\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test/test_domains.py"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert r.returncode not in (0, 5), r.stdout + r.stderr  # 5: no tests, which CI also refuses
    assert "the tests need ROS 2 Jazzy's rclpy" in r.stdout + r.stderr
    assert "passed" not in r.stdout and "skipped" not in r.stdout
