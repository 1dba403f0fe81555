"""A recorder whose output exists is refused from its command line, before rclpy and numpy are
imported (ros/early_checks.py): the same line as the started node's, in a fraction of the start-up
time, whether the output comes from -p or from a params file as ros2 launch writes one."""

import os
import subprocess
import sys

from piezo_scanner.ros.early_checks import recorder_refusal, ros_parameters


def _params_file(tmp_path, section: str, values: dict) -> str:
    import yaml

    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({section: {"ros__parameters": values}}))
    return str(path)


def test_parameters_come_from_params_files_and_p_in_rcl_order(tmp_path):
    f = _params_file(tmp_path, "/**", {"output": "a.mcap", "force": False, "scan": {"x": 1}})
    argv = ["--ros-args", "-r", "__ns:=/g", "--params-file", f, "-p", "output:=b.mcap"]
    p = ros_parameters(argv, "recorder")
    assert p["output"] == "b.mcap" and p["force"] is False and p["scan.x"] == 1
    other = _params_file(tmp_path, "/g/plant_emulator", {"output": "c.mcap"})
    assert "output" not in ros_parameters(["--ros-args", "--params-file", other], "recorder")
    assert ros_parameters(["-p", "output:=x"], "recorder") == {}  # not a ROS argument


def test_an_existing_output_is_refused_unless_forced_or_split(tmp_path):
    out = tmp_path / "scan.mcap"
    argv = ["--ros-args", "-p", f"output:={out}"]
    assert recorder_refusal(argv) is None  # not there yet
    out.write_bytes(b"x")
    line = recorder_refusal(argv)
    assert line == f"parameter 'output': {out} exists (accepted: a new file, or force / --force)"
    assert recorder_refusal(argv + ["-p", "force:=true"]) is None
    assert recorder_refusal(argv + ["-p", "max_bag_duration_s:=60.0"]) is None
    f = _params_file(tmp_path, "recorder", {"output": str(out)})
    assert recorder_refusal(["--ros-args", "--params-file", f]) == line


def test_the_recorder_executable_refuses_before_its_imports(tmp_path):
    out = tmp_path / "scan.mcap"
    out.write_bytes(b"x")
    exe = os.path.join(os.path.dirname(sys.executable), "recorder")
    r = subprocess.run(
        [exe, "--ros-args", "-p", f"output:={out}"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and r.stderr.strip() == (
        f"recorder: error: parameter 'output': {out} exists (accepted: a new file, or force / "
        "--force)"
    ), r.stderr
    # the console script's entry, in a process that says what it had imported when it refused
    probe = (
        "import sys\n"
        "from piezo_scanner.ros.entry import recorder\n"
        f"sys.argv = ['recorder', '--ros-args', '-p', 'output:={out}']\n"
        "try:\n"
        "    recorder()\n"
        "except SystemExit as e:\n"
        "    print(e.code, 'rclpy' in sys.modules, 'numpy' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.stdout.split() == ["2", "False", "False"], r.stdout + r.stderr
