#!/usr/bin/env bash
# One idempotent set-up step for the piezo_scanner checkout:
#   bash scripts/setup.sh          (from any directory)
#
# It makes .venv/ inside the checkout with the pinned packages of
# requirements.txt (ROS 2 Jazzy from PyPI), builds the interface package
# msg_defs/piezo_scanner_msgs straight into the venv prefix, and installs this
# checkout in editable mode (so .venv/bin/piezo-scanner exists). After it, no
# environment variable or `source` is needed: just use .venv/bin/python.
#
# When nothing it depends on changed (hash in .venv/.setup-stamp) it only runs
# a quick import check. Set PIEZO_SETUP_FORCE=1 to redo every step.
# Logs of the long steps go to build/setup-logs/.
set -Eeuo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"

VENV="$ROOT/.venv"
VPY="$VENV/bin/python"
STAMP="$VENV/.setup-stamp"
MSG_PKG=piezo_scanner_msgs
MSG_SRC="$ROOT/msg_defs/$MSG_PKG"
MSG_BUILD="$ROOT/build/$MSG_PKG"
LOGDIR="$ROOT/build/setup-logs"
T0=$SECONDS

STEP="start"
LOG=""
say() { printf '[setup %3ds] %s\n' "$((SECONDS - T0))" "$*"; }
step() { STEP="$1"; say "$1"; }
on_error() {
    local rc=$?
    echo "setup.sh: FAILED (exit $rc) in step: $STEP" >&2
    if [[ -n "$LOG" && -s "$LOG" ]]; then
        echo "---- last lines of $LOG ----" >&2
        tail -n 40 "$LOG" >&2 || true
        echo "---- (full log: $LOG) ----" >&2
    fi
    exit "$rc"
}
trap on_error ERR
die() { echo "setup.sh: ERROR in step '$STEP': $*" >&2; exit 1; }

# Run a long command with its output in a log file (shown on failure).
logged() {
    LOG="$LOGDIR/$1.log"; shift
    "$@" >"$LOG" 2>&1
    LOG=""
}

# A clean environment for everything below: no other venv, ROS install or
# Python path leaks in, and the wheels' LD_LIBRARY_PATH bootstrap runs anew
# for this venv (an inherited _ROS_WHEELS_BOOTSTRAP_COMPLETE would skip it).
unset PYTHONPATH PYTHONHOME CMAKE_PREFIX_PATH COLCON_PREFIX_PATH ROS_DISTRO \
      _ROS_WHEELS_BOOTSTRAP_COMPLETE PIP_REQUIRE_VIRTUALENV
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INPUT=1 PIP_PROGRESS_BAR=off

mkdir -p "$LOGDIR"
# Two set-ups of the same checkout at once would trample each other.
exec 9>"$ROOT/build/.setup.lock"
if command -v flock >/dev/null 2>&1; then
    flock 9
fi

# ---------------------------------------------------------------------------
# The stamp: a hash of everything the venv is made from.
compute_hash() {
    {
        echo "root=$ROOT"
        local f
        for f in requirements.txt setup.py setup.cfg package.xml scripts/setup.sh; do
            if [[ -f "$f" ]]; then
                printf '%s %s\n' "$f" "$(sha256sum <"$f" | cut -d' ' -f1)"
            else
                printf '%s missing\n' "$f"
            fi
        done
        find msg_defs -type f ! -name '*.pyc' ! -path '*/__pycache__/*' -print0 \
            | LC_ALL=C sort -z | xargs -0 -r sha256sum
    } | sha256sum | cut -d' ' -f1
}

# The checks that end every run (also the whole of a warm run).
quick_check() {
    [[ -x "$VPY" && -x "$VENV/bin/piezo-scanner" ]] || return 1
    [[ -f "$VENV/share/ament_index/resource_index/packages/piezo_scanner" ]] || return 1
    # A moved or copied checkout leaves scripts whose #! names the old venv.
    head -n 1 "$VENV/bin/piezo-scanner" | grep -qF "$VENV/bin/python" || return 1
    "$VPY" - "$ROOT" <<'PY'
import importlib.util, os, sys
root = sys.argv[1]
import rclpy  # noqa: F401
from rclpy.serialization import deserialize_message, serialize_message
from piezo_scanner_msgs.msg import DriveCommand, Measurement
m = Measurement(sample=7, v_x_minus=1.25, v_y_minus=-0.5, d_x=1e-9, d_y=-2e-9)
m.stamp.sec, m.stamp.nanosec = 3, 50000
assert deserialize_message(serialize_message(m), Measurement) == m
c = DriveCommand(sample=7, x_plus=10.0, y_plus=-10.0)
assert deserialize_message(serialize_message(c), DriveCommand) == c
spec = importlib.util.find_spec('piezo_scanner')
where = os.path.realpath(os.path.dirname(spec.origin)) if spec and spec.origin else None
if where != os.path.join(os.path.realpath(root), 'piezo_scanner'):
    sys.exit('piezo_scanner is not the editable install of this checkout: %s' % where)
PY
}

# share/piezo_scanner as ros2 finds things in it: `ros2 launch PKG FILE` looks for FILE with an
# os.walk of the share directory, which does not descend into a directory symlink. So launch/ and
# config/ are real directories there, holding a link to each file of the checkout's (edits show at
# once; a file added or removed shows after the next set-up, warm runs included).
share_files() {
    local share="$VENV/share/piezo_scanner" d f
    mkdir -p "$share"
    ln -sfn "$ROOT/package.xml" "$share/package.xml"
    for d in config launch; do
        [[ -L "$share/$d" ]] && rm -f "$share/$d"  # a directory link of an older set-up
        mkdir -p "$share/$d"
        find "$share/$d" -maxdepth 1 -type l -delete
        for f in "$ROOT/$d"/*; do
            [[ -f "$f" ]] && ln -sfn "$f" "$share/$d/$(basename "$f")"
        done
    done
}

HASH="$(compute_hash)"
if [[ "${PIEZO_SETUP_FORCE:-0}" != 1 && -f "$STAMP" && "$(cat "$STAMP")" == "$HASH" ]]; then
    step "nothing changed since the last set-up: quick check"
    if quick_check; then
        share_files
        say "ok: .venv is ready (rclpy, piezo_scanner_msgs, piezo-scanner)"
        exit 0
    fi
    say "quick check failed: doing the full set-up"
fi

# ---------------------------------------------------------------------------
step "checking build tools (cmake, g++, make) and Python 3.11"
PYTHON="${PYTHON:-}"
if [[ -z "$PYTHON" ]]; then
    for cand in python3.11 python3; do
        if command -v "$cand" >/dev/null 2>&1 &&
           [[ "$("$cand" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)" == 3.11 ]]; then
            PYTHON="$("$cand" -c 'import sys; print(sys.executable)')"; break
        fi
    done
fi
[[ -n "$PYTHON" ]] || die "no Python 3.11 found (python3.11 or python3); the ROS Jazzy wheels are cp311 only. Set PYTHON=/path/to/python3.11."

apt_pkgs=()
for tool in cmake g++ make; do
    command -v "$tool" >/dev/null 2>&1 || apt_pkgs+=("$tool")
done
# `ip` (iproute2) for the two-host scan over network namespaces (scripts/two_hosts.sh,
# test/test_two_hosts.py): installed where it can be (as root), optional elsewhere.
if ! command -v ip >/dev/null 2>&1 && [[ "$(id -u)" == 0 ]]; then
    apt_pkgs+=(iproute2)
fi
# Debian's own python3 needs python3-venv for `-m venv` and python3-dev for
# Python.h (the message build compiles a C extension).
if ! "$PYTHON" -c 'import ensurepip, venv' >/dev/null 2>&1; then
    [[ "$PYTHON" == /usr/bin/* ]] || die "$PYTHON has no venv/ensurepip module"
    apt_pkgs+=(python3-venv)
fi
if [[ ! -f "$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')/Python.h" ]]; then
    [[ "$PYTHON" == /usr/bin/* ]] || die "$PYTHON has no Python.h (development headers)"
    apt_pkgs+=(python3-dev)
fi
if ((${#apt_pkgs[@]})); then
    step "installing missing system packages with apt-get: ${apt_pkgs[*]}"
    SUDO=()
    if [[ "$(id -u)" != 0 ]]; then
        command -v sudo >/dev/null 2>&1 ||
            die "need root (or sudo) to apt-get install: ${apt_pkgs[*]}"
        SUDO=(sudo -n env DEBIAN_FRONTEND=noninteractive)
    fi
    export DEBIAN_FRONTEND=noninteractive
    logged apt-update "${SUDO[@]}" apt-get update
    logged apt-install "${SUDO[@]}" apt-get install -y --no-install-recommends "${apt_pkgs[@]}"
    for tool in cmake g++ make; do
        command -v "$tool" >/dev/null 2>&1 || die "$tool still missing after apt-get install"
    done
fi

# ---------------------------------------------------------------------------
step "virtual environment .venv/"
new_venv=0
if [[ -d "$VENV" ]]; then
    # Recreate a venv that is broken, of another Python, or moved from elsewhere.
    if ! "$VPY" -c 'import sys; assert sys.version_info[:2] == (3, 11)' >/dev/null 2>&1 ||
       [[ "$("$VPY" -c 'import sys; print(sys.prefix)' 2>/dev/null)" != "$VENV" ]] ||
       { [[ -f "$VENV/bin/pip" ]] && ! head -n 1 "$VENV/bin/pip" | grep -qF "$VENV/bin/python"; }; then
        say "existing .venv is unusable here: recreating it"
        rm -rf "$VENV"
    fi
fi
if [[ ! -d "$VENV" ]]; then
    say "creating .venv with $PYTHON"
    logged venv "$PYTHON" -m venv "$VENV"
    new_venv=1
fi
rm -f "$STAMP"   # written again only when every step below has passed
export VIRTUAL_ENV="$VENV"
export PATH="$VENV/bin:$PATH"

step "pip packages (pinned in requirements.txt)"
pip_pin="$(grep -E '^pip==' requirements.txt || true)"
[[ -n "$pip_pin" ]] || die "requirements.txt has no pip== pin"
logged pip-bootstrap "$VPY" -m pip install "$pip_pin"
logged pip "$VPY" -m pip install -r requirements.txt

step "patching the wheels' *__rosidl_generator_pyExport.cmake include paths"
"$VPY" - "$VENV" <<'PY'
# The wheels' exported targets name the wheel builder's Python and numpy include
# dirs (/opt/python/cp311-cp311/...), which do not exist here; CMake stops on a
# "non-existent path". Point them at this venv's. Idempotent.
import glob, os, re, sys, sysconfig
import numpy
venv = sys.argv[1]
py_inc = sysconfig.get_paths()['include']
np_inc = numpy.get_include()
files = sorted(glob.glob(os.path.join(venv, 'share', '*', 'cmake',
                                      '*__rosidl_generator_pyExport.cmake')))
if not files:
    sys.exit('no *__rosidl_generator_pyExport.cmake file under %s/share' % venv)
pat = re.compile(r'(INTERFACE_INCLUDE_DIRECTORIES\s+")([^"]*)(")')
changed, bad = 0, []
def fix(path):
    if os.path.isdir(path):
        return path
    if re.search(r'/include/python3\.\d+$', path):
        return py_inc
    if '/numpy/' in path and path.endswith('/include'):
        return np_inc
    return path
for f in files:
    text = open(f).read()
    def repl(m):
        parts = [fix(p) for p in m.group(2).split(';') if p]
        bad.extend(p for p in parts if not os.path.isdir(p))
        return m.group(1) + ';'.join(parts) + m.group(3)
    new = pat.sub(repl, text)
    if new != text:
        open(f, 'w').write(new)
        changed += 1
if bad:
    sys.exit('include dirs still missing after the patch: %s' % sorted(set(bad)))
print('[setup]      %d files, %d rewritten (Python %s, numpy %s)'
      % (len(files), changed, py_inc, np_inc))
PY

step "building $MSG_PKG into the venv (cmake; log: build/setup-logs/msg-*.log)"
[[ -f "$MSG_SRC/CMakeLists.txt" ]] || die "missing $MSG_SRC/CMakeLists.txt"
# A fresh venv, or a build dir configured for another source/prefix, starts clean.
if [[ -f "$MSG_BUILD/CMakeCache.txt" ]]; then
    if ((new_venv)) ||
       ! grep -qxF "CMAKE_HOME_DIRECTORY:INTERNAL=$MSG_SRC" "$MSG_BUILD/CMakeCache.txt" ||
       ! grep -qxF "CMAKE_INSTALL_PREFIX:PATH=$VENV" "$MSG_BUILD/CMakeCache.txt"; then
        say "stale build dir: removing build/$MSG_PKG"
        rm -rf "$MSG_BUILD"
    fi
fi
export AMENT_PREFIX_PATH="$VENV"   # else: "No 'rosidl_typesupport_c' found"
logged msg-configure cmake -S "$MSG_SRC" -B "$MSG_BUILD" \
    -DCMAKE_INSTALL_PREFIX="$VENV" -DCMAKE_BUILD_TYPE=Release \
    -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$VPY" -DPython3_FIND_VIRTUALENV=ONLY
logged msg-build cmake --build "$MSG_BUILD" -j "$(nproc 2>/dev/null || echo 2)"
logged msg-install cmake --install "$MSG_BUILD"

step "pip install -e . (editable piezo_scanner; console scripts into .venv/bin)"
[[ -f "$ROOT/piezo_scanner/__init__.py" ]] ||
    die "piezo_scanner/__init__.py is missing: the Python package is not there yet"
# --use-pep517 --no-build-isolation: a PEP 660 editable install built by the
# venv's pinned setuptools. It ignores setup.cfg's [develop] script_dir (that
# is for colcon/`ros2 run`) and writes the console scripts into .venv/bin.
logged pip-editable "$VPY" -m pip install --no-deps --no-build-isolation --use-pep517 -e "$ROOT"
[[ -x "$VENV/bin/piezo-scanner" ]] ||
    die ".venv/bin/piezo-scanner was not created by pip install -e . (see build/setup-logs/pip-editable.log)"

step "registering piezo_scanner in the venv's ament index (for ros2 and ament_index_python)"
# pip's editable install leaves out setup.py's data_files: the index marker, share/piezo_scanner
# and lib/piezo_scanner/<exe> (where `ros2 run` looks) are made here, as links into the checkout
# and .venv/bin, so that AMENT_PREFIX_PATH=.venv (scripts/env.sh) finds the package as colcon's
# install/ does.
mkdir -p "$VENV/share/ament_index/resource_index/packages" "$VENV/share/piezo_scanner" \
    "$VENV/lib/piezo_scanner"
: >"$VENV/share/ament_index/resource_index/packages/piezo_scanner"
share_files
for exe in $("$VPY" - "$ROOT/setup.py" <<'PY'
import ast, sys
tree = ast.parse(open(sys.argv[1]).read())
for node in tree.body:
    if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == 'NODE_EXECUTABLES':
        print(' '.join(e.split('=')[0].strip() for e in ast.literal_eval(node.value)))
PY
); do
    [[ -x "$VENV/bin/$exe" ]] || die ".venv/bin/$exe is missing (a NODE_EXECUTABLES entry of setup.py)"
    ln -sfn "../../bin/$exe" "$VENV/lib/piezo_scanner/$exe"
done

step "checking: import rclpy, piezo_scanner_msgs messages, serialize_message"
LOG="$LOGDIR/check.log"
if ! quick_check >"$LOG" 2>&1; then
    cat "$LOG" >&2
    die "the installed venv does not work: import rclpy / piezo_scanner_msgs / serialize_message failed"
fi
LOG=""

# The hash taken at the start: a file changed during this run makes the next run full.
echo "$HASH" >"$STAMP"
say "done: .venv is ready ($(du -sh "$VENV" 2>/dev/null | cut -f1)); use .venv/bin/python"
