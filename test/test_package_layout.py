"""Installation layout of the piezo_scanner packages.

* `colcon build --packages-select piezo_scanner` (the venv's colcon) of a copy of
  the checkout, into tmp_path, gives the layout `ros2 run` needs: the ament
  index marker, share/piezo_scanner/package.xml, the config files and an
  executable lib/piezo_scanner/<exe> for every entry of setup.NODE_EXECUTABLES.
* The console scripts of setup.py point at importable callables.
* The generated messages piezo_scanner_msgs (built by scripts/setup.sh into the
  venv) have the specified fields and round-trip through CDR serialization.

Run with the venv's Python (`.venv/bin/python -m pytest test`), after
`bash scripts/setup.sh`.
"""

from __future__ import annotations

import ast
import configparser
import importlib
import importlib.util
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from common import LAUNCH, launch_description, wait_for

ROOT = Path(__file__).resolve().parents[1]

# rosidl_parser's lark-parser 0.12 (imported with every message type support)
# warns about sre_parse on Python 3.11.
pytestmark = pytest.mark.filterwarnings('ignore::DeprecationWarning:lark.*')

PKG = 'piezo_scanner'
VENV_BIN = Path(sys.executable).parent


def _node_executables() -> list[str]:
    """setup.NODE_EXECUTABLES, read from setup.py without running setup()."""
    tree = ast.parse((ROOT / 'setup.py').read_text(), filename='setup.py')
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == 'NODE_EXECUTABLES' for t in node.targets
        ):
            value = ast.literal_eval(node.value)
            assert isinstance(value, list) and all(isinstance(v, str) for v in value), (
                'NODE_EXECUTABLES in setup.py must be a literal list of strings'
            )
            return value
    raise AssertionError('setup.py has no NODE_EXECUTABLES = [...] assignment')


def _entry_name(entry: str) -> str:
    name, sep, target = entry.partition('=')
    assert sep and name.strip() and ':' in target, f'bad console_scripts entry: {entry!r}'
    return name.strip()


NODE_EXECUTABLES = _node_executables()
IGNORE_IN_COPY = shutil.ignore_patterns(
    '.git',
    '.venv',
    'build',
    'install',
    'log',
    'bags',
    '__pycache__',
    '*.egg-info',
    '.pytest_cache',
    '*.pyc',
)


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory) -> Path:
    """colcon build of a copy of the checkout; returns install/piezo_scanner."""
    colcon = VENV_BIN / 'colcon'
    if not colcon.is_file():
        pytest.fail(
            f'{colcon} is missing: run `bash scripts/setup.sh` and run the '
            f'tests with .venv/bin/python'
        )
    work = tmp_path_factory.mktemp('colcon')
    src = work / 'src' / PKG
    shutil.copytree(ROOT, src, ignore=IGNORE_IN_COPY)
    # Only the ament_python package: the interface package is built by setup.sh.
    shutil.rmtree(src / 'msg_defs', ignore_errors=True)

    env = dict(os.environ)
    venv = str(VENV_BIN.parent)
    env['PATH'] = str(VENV_BIN) + os.pathsep + env.get('PATH', '')
    env['VIRTUAL_ENV'] = venv
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in [venv, env.get('AMENT_PREFIX_PATH', '')] if p
    )
    env['COLCON_HOME'] = str(work / 'colcon_home')  # no user defaults
    env.pop('COLCON_DEFAULTS_FILE', None)
    cmd = [
        str(colcon),
        '--log-base',
        str(work / 'log'),
        'build',
        '--base-paths',
        str(work / 'src'),
        '--build-base',
        str(work / 'build'),
        '--install-base',
        str(work / 'install'),
        '--packages-select',
        PKG,
        '--event-handlers',
        'console_direct-',
        'console_stderr+',
    ]
    proc = subprocess.run(
        cmd,
        cwd=work,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, (
        f'colcon build failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}'
    )
    install = work / 'install' / PKG
    assert install.is_dir(), f'no {install}:\n{proc.stdout}\n{proc.stderr}'
    return install


def test_setup_cfg_puts_scripts_in_lib_pkg():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'setup.cfg')
    assert cfg.get('develop', 'script_dir') == f'$base/lib/{PKG}'
    assert cfg.get('install', 'install_scripts') == f'$base/lib/{PKG}'


def test_ament_index_marker_installed(colcon_install):
    marker = colcon_install / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    assert marker.is_file()


def test_package_xml_installed(colcon_install):
    installed = colcon_install / 'share' / PKG / 'package.xml'
    assert installed.is_file()
    assert installed.read_bytes() == (ROOT / 'package.xml').read_bytes()


def test_config_files_installed(colcon_install):
    sources = sorted(p.name for p in (ROOT / 'config').glob('*.yaml'))
    assert sources, 'config/ has no *.yaml file'
    installed = sorted(p.name for p in (colcon_install / 'share' / PKG / 'config').glob('*.yaml'))
    assert installed == sources
    # the Fast DDS profile the nodes point FASTRTPS_DEFAULT_PROFILES_FILE at
    assert (colcon_install / 'share' / PKG / 'config' / 'fastdds_profile.xml').is_file()


def test_executables_installed_for_ros2_run(colcon_install):
    lib = colcon_install / 'lib' / PKG
    expected = ['piezo-scanner'] + [_entry_name(e) for e in NODE_EXECUTABLES]
    for name in expected:
        exe = lib / name
        assert exe.is_file(), (
            f'{exe} missing (have: {sorted(os.listdir(lib)) if lib.is_dir() else "no dir"})'
        )
        assert os.access(exe, os.X_OK), f'{exe} is not executable'


def test_console_scripts_resolve(colcon_install):
    """Every installed console script names a module:function that exists."""
    eps = list(colcon_install.glob(f'lib/python3*/site-packages/{PKG}-*.egg-info/entry_points.txt'))
    assert len(eps) == 1, eps
    parser = configparser.ConfigParser(delimiters=('=',))
    parser.optionxform = str
    parser.read(eps[0])
    scripts = dict(parser.items('console_scripts'))
    wanted = {'piezo-scanner'} | {_entry_name(e) for e in NODE_EXECUTABLES}
    assert wanted <= set(scripts), (wanted, scripts)
    for name, target in scripts.items():
        module, _, func = target.strip().partition(':')
        obj = importlib.import_module(module.strip())
        for part in func.strip().split('.'):
            obj = getattr(obj, part)
        assert callable(obj), f'{name} = {target}: not callable'


@pytest.mark.skipif(sys.prefix == sys.base_prefix, reason='not run from a venv')
def test_editable_install_puts_cli_into_venv_bin():
    exe = VENV_BIN / 'piezo-scanner'
    assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing: run scripts/setup.sh'
    assert not (VENV_BIN.parent / 'lib' / PKG / 'piezo-scanner').exists(), (
        'a legacy `setup.py develop` install put piezo-scanner into .venv/lib/piezo_scanner'
    )


# --- generated messages -----------------------------------------------------


def test_message_fields():
    from piezo_scanner_msgs.msg import DriveCommand, Measurement

    assert DriveCommand.get_fields_and_field_types() == {
        'sample': 'uint64',
        'stamp': 'builtin_interfaces/Time',
        'x_plus': 'double',
        'y_plus': 'double',
        'sender_id': 'uint64',
    }
    assert Measurement.get_fields_and_field_types() == {
        'sample': 'uint64',
        'stamp': 'builtin_interfaces/Time',
        'v_x_minus': 'double',
        'v_y_minus': 'double',
        'd_x': 'double',
        'd_y': 'double',
        'sender_id': 'uint64',
    }


def test_messages_round_trip_cdr():
    from builtin_interfaces.msg import Time
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rclpy.serialization import deserialize_message, serialize_message

    cmd = DriveCommand(
        sample=2**64 - 1,
        stamp=Time(sec=12, nanosec=345_678_901),
        x_plus=123.456,
        y_plus=-1e-12,
        sender_id=0x0123456789ABCDEF,
    )
    meas = Measurement(
        sample=20_000,
        stamp=Time(sec=1, nanosec=50_000),
        v_x_minus=-0.125,
        v_y_minus=3.5,
        d_x=1.5e-6,
        d_y=-2.25e-9,
        sender_id=2**64 - 1,
    )
    for msg in (cmd, meas):
        data = serialize_message(msg)
        assert isinstance(data, bytes) and data[:2] == b'\x00\x01'  # CDR little endian
        back = deserialize_message(data, type(msg))
        assert back == msg
        assert serialize_message(back) == data
    # 4 bytes encapsulation + uint64 + Time (2 x 4) + 2 x float64 + uint64 sender_id
    assert len(serialize_message(cmd)) == 4 + 8 + 8 + 16 + 8
    assert len(serialize_message(meas)) == 4 + 8 + 8 + 32 + 8


# --- the installed executables, as `ros2 run piezo_scanner <exe>` starts them ----------------


def test_executables_exchange_messages_and_stop_cleanly_on_sigint(colcon_install, ros):
    """Start lib/piezo_scanner/<exe> of the colcon install for the three nodes, see measurements
    flow, then SIGINT each process group twice, 50 ms apart (a terminal's Ctrl-C under `ros2
    launch`: the terminal's and the one launch forwards): exit 0, no traceback."""
    import signal

    from piezo_scanner_msgs.msg import Measurement

    from piezo_scanner.ros.qos import SAMPLE_QOS

    env = dict(os.environ)
    site = next(colcon_install.glob('lib/python3*/site-packages'))
    env['PYTHONPATH'] = str(site)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(colcon_install), str(VENV_BIN.parent)])
    procs = {}
    node = ros.node('layout_tester')
    got = []
    node.create_subscription(Measurement, 'measurement', lambda m: got.append(m.sample), SAMPLE_QOS)
    ex = ros.executor(node)
    try:
        for name in ('raster_generator', 'pvpf_controller', 'plant_emulator'):
            # the plant starts once the controller and this tester both hear its measurements
            extra = ['-p', 'min_subscribers:=2'] if name == 'plant_emulator' else []
            procs[name] = subprocess.Popen(
                [
                    str(colcon_install / 'lib' / PKG / name),
                    '--ros-args',
                    '-p',
                    'status_period_s:=0.2',
                    *extra,
                ],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )

        def flowing():
            for name, p in procs.items():
                assert p.poll() is None, f'{name} exited early: {p.communicate()}'
            return len(got) >= 200

        wait_for(
            flowing,
            60,
            '200 measurements',
            poll=lambda: ex.spin_once(timeout_sec=0.05),
            detail=lambda: f'got {len(got)}',
        )
        for _ in range(2):
            for p in procs.values():
                os.killpg(p.pid, signal.SIGINT)
            time.sleep(0.05)
        for name, p in procs.items():
            try:
                out, err = p.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                out, err = p.communicate()
                raise AssertionError(f'{name} did not stop within 60 s of SIGINT:\n{err[-3000:]}')
            assert p.returncode == 0, f'{name}: exit {p.returncode}\n{err}'
            assert 'Traceback' not in out + err, f'{name}:\n{err}'
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        ros.close()
    # every sample from the first on (a stalled start may repeat one: the retransmission rule)
    assert sorted(set(got))[:50] == list(range(50))


def test_nodes_use_the_package_fastdds_profile_unless_the_user_sets_one(tmp_path):
    """qos points Fast DDS at config/fastdds_profile.xml (a 50 ms heartbeat, participant
    announcements every 0.5 s) before rclpy starts."""
    import xml.etree.ElementTree as ET

    ns = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(ROOT / 'config' / 'fastdds_profile.xml').getroot()
    hb = root.find('p:data_writer/p:times/p:heartbeatPeriod', ns)
    assert root.find('p:data_writer', ns).get('is_default_profile') == 'true'
    assert int(hb.find('p:sec', ns).text) + int(hb.find('p:nanosec', ns).text) * 1e-9 == 0.05
    # participant announcements every 0.5 s (one process per node waited 3 s for discovery at the
    # first periodic announcement)
    part = root.find('p:participant', ns)
    la = part.find('p:rtps/p:builtin/p:discovery_config/p:leaseAnnouncement', ns)
    assert part.get('is_default_profile') == 'true'
    assert int(la.find('p:sec', ns).text) + int(la.find('p:nanosec', ns).text) * 1e-9 == 0.5
    code = 'import os, piezo_scanner.ros.qos; print(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"])'
    env = {k: v for k, v in os.environ.items() if k != 'FASTRTPS_DEFAULT_PROFILES_FILE'}
    out = subprocess.run(
        [sys.executable, '-c', code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip().endswith('config/fastdds_profile.xml')
    # and Fast DDS itself takes it: no XMLPARSER error when a node is made (it rejects unknown
    # elements)
    make = (
        'import piezo_scanner.ros.lifecycle as r, rclpy; ctx = r.init_context([]); '
        'rclpy.create_node("profile_check", context=ctx); print("made")'
    )
    out = subprocess.run(
        [sys.executable, '-c', make], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.stdout.strip() == 'made' and 'XMLPARSER' not in out.stderr, out.stderr
    own = str(tmp_path / 'mine.xml')
    out = subprocess.run(
        [sys.executable, '-c', code],
        env={**env, 'FASTRTPS_DEFAULT_PROFILES_FILE': own},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == own


# --- the launch file (the launch packages are not on PyPI: checked by parsing it)
# --------------------------------------------------------------------------------------------


def _launch_nodes():
    """(executable, [parameter names set by dict literals]) of each Node(...) of the launch file."""
    import ast

    tree = ast.parse(LAUNCH.read_text())
    out = []
    for call in ast.walk(tree):
        if not (isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'Node'):
            continue
        kw = {k.arg: k.value for k in call.keywords}
        names = []
        for item in getattr(kw.get('parameters'), 'elts', []):
            if isinstance(item, ast.Dict):
                names += [ast.literal_eval(k) for k in item.keys if k is not None]
        out.append((ast.literal_eval(kw['executable']), names))
    return out, tree


def test_the_launch_file_names_our_executables_and_parameters_they_declare():
    import ast

    from piezo_scanner.ros.parameters import RECORDER_DEFAULTS, node_defaults

    nodes, tree = _launch_nodes()
    assert sorted(e for e, _ in nodes) == [
        'plant_emulator',
        'pvpf_controller',
        'raster_generator',
        'recorder',
    ]
    for exe, names in nodes:
        assert exe in [_entry_name(e) for e in NODE_EXECUTABLES], exe
        declared = RECORDER_DEFAULTS if exe == 'recorder' else node_defaults(exe)
        assert names and all(n in declared for n in names), (exe, names)
    # every LaunchConfiguration used is declared as an argument; the README's four exist
    used = {
        ast.literal_eval(c.args[0])
        for c in ast.walk(tree)
        if isinstance(c, ast.Call) and getattr(c.func, 'id', '') == 'LaunchConfiguration'
    }
    declared = {
        ast.literal_eval(c.args[0])
        for c in ast.walk(tree)
        if isinstance(c, ast.Call) and getattr(c.func, 'id', '') == 'DeclareLaunchArgument'
    }
    assert used <= declared and {'config', 'duration_s', 'namespace', 'output'} <= declared


class _Context:
    is_shutdown = False


class _Exited:
    def __init__(self, exe, code):
        self.cmd = [f'/prefix/lib/{PKG}/{exe}', '--ros-args']
        self.returncode = code


def test_the_launch_ends_when_the_recorder_finishes_and_fails_when_a_node_does():
    module, entities = launch_description()
    handlers = [e for e in entities if type(e).__name__ == 'RegisterEventHandler']
    assert len(handlers) == 1
    on_exit = handlers[0].args[0]
    assert type(on_exit).__name__ == 'OnProcessExit' and 'target_action' not in on_exit.kwargs
    answer = on_exit.kwargs['on_exit']
    # the recorder finished its file at the scan's end: Shutdown (launch exits 0)
    got = answer(_Exited('recorder', 0), _Context())
    assert [type(a).__name__ for a in got] == ['LogInfo', 'Shutdown']
    # a loop node done with its part: the launch goes on (the recorder ends it)
    for exe in ('plant_emulator', 'pvpf_controller', 'raster_generator'):
        assert answer(_Exited(exe, 0), _Context()) is None
    # the recorder's end decided the launch: the nodes stopped by the shutdown add nothing
    assert answer(_Exited('plant_emulator', -2), _Context()) is None
    # a refusal at start (exit 2), a repeated Ctrl-C (130), a signal: an error, so exit 1; only the
    # first such exit of a launch is reported (the others are the shutdown's)
    for exe, code, text in [
        ('recorder', 2, 'code 2'),
        ('plant_emulator', 130, 'code 130'),
        ('pvpf_controller', -9, 'signal SIGKILL'),
    ]:
        module, entities = launch_description()  # a launch of its own
        answer = (
            next(e for e in entities if type(e).__name__ == 'RegisterEventHandler')
            .args[0]
            .kwargs['on_exit']
        )
        (fail,) = answer(_Exited(exe, code), _Context())
        assert type(fail).__name__ == 'OpaqueFunction'
        with pytest.raises(module.NodeExited, match=f'{exe} exited with {text}'):
            fail.kwargs['function'](None)
        for other in ('raster_generator', 'plant_emulator'):
            assert answer(_Exited(other, -2), _Context()) is None
    # a Ctrl-C: launch stops its nodes; one still starting dies by the SIGINT, one running exits
    # 0: neither is a failure; a node cut short by a repeated Ctrl-C (130) is
    module, entities = launch_description()
    answer = (
        next(e for e in entities if type(e).__name__ == 'RegisterEventHandler')
        .args[0]
        .kwargs['on_exit']
    )
    stopping = _Context()
    stopping.is_shutdown = True
    for exe, code in (('plant_emulator', -2), ('pvpf_controller', -15), ('raster_generator', 0)):
        assert answer(_Exited(exe, code), stopping) is None
    (fail,) = answer(_Exited('recorder', 130), stopping)
    assert type(fail).__name__ == 'OpaqueFunction'
    # plant and controller wait for the recorder too: it hears sample 0
    nodes = {e.kwargs['executable']: e for e in entities if type(e).__name__ == 'Node'}
    for exe in ('plant_emulator', 'pvpf_controller'):
        dicts = [p for p in nodes[exe].kwargs['parameters'] if isinstance(p, dict)]
        assert {'min_subscribers': 2} in dicts


def test_launch_file_installed(colcon_install):
    installed = colcon_install / 'share' / PKG / 'launch' / LAUNCH.name
    assert installed.is_file() and installed.read_bytes() == LAUNCH.read_bytes()


# --- the ament index: the venv alone, and a colcon install with the venv (scripts/env.sh)
# --------------------------------------------------------------------------------------------

_FIND = (
    'import json, os; from ament_index_python.packages import get_package_prefix as p, '
    'get_package_share_directory as s; '
    'print(json.dumps({"pkg": p("piezo_scanner"), "msgs": p("piezo_scanner_msgs"), '
    '"share": s("piezo_scanner")}))'
)


def _find_after_env_sh(ament_prefix_path: str | None) -> dict:
    import json

    env = {k: v for k, v in os.environ.items() if k != 'AMENT_PREFIX_PATH'}
    if ament_prefix_path:
        env['AMENT_PREFIX_PATH'] = ament_prefix_path
    r = subprocess.run(
        ['bash', '-c', f'source scripts/env.sh && python -c \'{_FIND}\''],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_venv_alone_is_an_ament_prefix_of_both_packages():
    venv = str(ROOT / '.venv')
    got = _find_after_env_sh(None)
    assert got['pkg'] == venv and got['msgs'] == venv
    share = Path(got['share'])
    assert (share / 'package.xml').is_file() and (share / 'launch' / LAUNCH.name).is_file()
    for name in (_entry_name(e) for e in NODE_EXECUTABLES):  # where `ros2 run` looks
        exe = Path(venv) / 'lib' / PKG / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe


def _walk_finds(share: Path) -> dict:
    """What `ros2 launch PKG FILE` finds in ``share`` (ros2launch's lookup: an os.walk of the
    package's share directory, which does not descend into directory symlinks), by file name."""
    found = {}
    for dirpath, _, files in os.walk(share):
        for f in files:
            found.setdefault(f, Path(dirpath) / f)
    return found


def _share_holds_every_launch_and_config_file(share: Path) -> None:
    found = _walk_finds(share)
    for sub in ('launch', 'config'):
        for f in sorted((ROOT / sub).iterdir()):
            if f.is_file():
                assert f.name in found, f'{f.name}: not found by an os.walk of {share}'
                assert found[f.name].read_bytes() == f.read_bytes(), found[f.name]


def test_ros2_launch_finds_every_launch_file_by_package_in_the_venv():
    share = Path(_find_after_env_sh(None)['share'])
    _share_holds_every_launch_and_config_file(share)


def test_ros2_launch_finds_every_launch_file_by_package_in_a_colcon_install(colcon_install):
    _share_holds_every_launch_and_config_file(colcon_install / 'share' / PKG)


def test_a_colcon_install_and_the_venv_together(colcon_install):
    got = _find_after_env_sh(str(colcon_install))
    assert got['pkg'] == str(colcon_install)  # the install's package wins
    assert got['msgs'] == str(ROOT / '.venv')  # the messages come from the venv


def test_every_node_executable_answers_help_and_exits():
    """`ros2 run piezo_scanner EXE --help` (before --ros-args) prints the node's usage and exits 0,
    instead of starting the node (a generator would scan forever)."""
    for name in (_entry_name(e) for e in NODE_EXECUTABLES):
        r = subprocess.run(
            [str(VENV_BIN / name), '--help'], capture_output=True, text=True, timeout=60
        )
        assert r.returncode == 0, (name, r.stderr)
        assert r.stdout.startswith(f'usage: {name} ') and '--params-file' in r.stdout, r.stdout


def test_the_launch_respawns_loop_nodes_with_respawn_true_and_keeps_the_recorders_exit():
    module, entities = launch_description()
    declared = [e.args[0] for e in entities if type(e).__name__ == 'DeclareLaunchArgument']
    respawn_arg = next(e for e in entities if getattr(e, 'args', ('',))[:1] == ('respawn',))
    assert 'respawn' in declared and respawn_arg.kwargs['default_value'] == 'false'
    nodes = {e.kwargs['executable']: e for e in entities if type(e).__name__ == 'Node'}
    for exe in ('plant_emulator', 'pvpf_controller', 'raster_generator'):
        r = nodes[exe].kwargs['respawn']
        assert type(r).__name__ == 'LaunchConfiguration' and r.args == ('respawn',), exe
        assert nodes[exe].kwargs['respawn_delay'] > 0
    assert 'respawn' not in nodes['recorder'].kwargs  # its exit ends the launch

    def answer_of(respawn):
        module, entities = launch_description()
        context = _Context()
        context.launch_configurations = {'respawn': respawn}
        on_exit = (
            next(e for e in entities if type(e).__name__ == 'RegisterEventHandler')
            .args[0]
            .kwargs['on_exit']
        )
        return lambda exe, code: on_exit(_Exited(exe, code), context)

    # respawn:=true: a killed loop node is started again by launch, the launch goes on
    answer = answer_of('true')
    for exe in ('plant_emulator', 'pvpf_controller', 'raster_generator'):
        assert answer(exe, -9) is None and answer(exe, 0) is None
    (fail,) = answer('recorder', 2)
    assert type(fail).__name__ == 'OpaqueFunction'
    answer = answer_of('true')
    assert [type(a).__name__ for a in answer('recorder', 0)] == ['LogInfo', 'Shutdown']
    # respawn:=false: the first such exit ends the launch, as before
    (fail,) = answer_of('false')('plant_emulator', -9)
    with pytest.raises(RuntimeError, match='plant_emulator exited with signal SIGKILL'):
        fail.kwargs['function'](None)  # (NodeExited of that launch's module)
