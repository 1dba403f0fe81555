# Source it from bash or zsh: `source scripts/env.sh` (from anywhere).
# It makes the checkout's venv (.venv: piezo_scanner, its messages, the ROS 2 Jazzy wheels) and a
# colcon install of this checkout (install/, if one was built) visible together, to `ros2` and to
# ament_index_python: the install's setup script first (if there is one; its piezo_scanner then
# wins), then the venv at the end of AMENT_PREFIX_PATH (it brings the messages and, without an
# install, piezo_scanner itself) and at the front of PATH, so that `ros2 pkg list` shows
# piezo_scanner and piezo_scanner_msgs, and `ros2 run piezo_scanner <node>` finds the executables.
_ps_top="$(cd "$(dirname "${BASH_SOURCE[0]:-${(%):-%x}}")/.." && pwd)"
if [ ! -d "$_ps_top/.venv" ]; then
    echo "scripts/env.sh: no $_ps_top/.venv: run bash scripts/setup.sh first" >&2
else
    if [ -f "$_ps_top/install/setup.bash" ] && [ -n "${BASH_VERSION:-}" ]; then
        . "$_ps_top/install/setup.bash"
    elif [ -f "$_ps_top/install/setup.zsh" ] && [ -n "${ZSH_VERSION:-}" ]; then
        . "$_ps_top/install/setup.zsh"
    fi
    case ":${AMENT_PREFIX_PATH:-}:" in
        *":$_ps_top/.venv:"*) ;;
        *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$_ps_top/.venv" ;;
    esac
    export PATH="$_ps_top/.venv/bin:$PATH"
fi
unset _ps_top
