#!/usr/bin/env bash
# Installs the MuJoCo simulator server (sim/mujoco/server.py) into its own virtual environment,
# then either exits (--install-only) or runs the server on stdin/stdout (the Rust side starts
# it this way: `--robot mujoco:SCENE`).
#
#   tools/mujoco-sim.sh [--venv DIR] [--install-only] [--print-python] [SERVER-ARGS...]
#
#   --venv DIR       where the virtual environment lives (default: $MUJOCO_SIM_VENV, else
#                    ${TMPDIR:-/tmp}/tacfilm-mujoco-sim); reused when it holds the pins below
#   --install-only   install, then exit
#   --print-python   install, then print the venv's python (what the Rust side runs)
#
# The FR3 model comes from $TACFILM_SHARED/sim/fr3 ($TACFILM_SHARED defaults to ../shared
# beside the repository). Rendering is offscreen through EGL (Debian: libegl1 libegl-mesa0
# libgl1-mesa-dri), MUJOCO_GL=egl PYOPENGL_PLATFORM=egl.
#
# Exit codes: 0 ok, 3 install failed, 4 model missing, other: the server's own.
set -euo pipefail

MUJOCO_VERSION=3.2.7
NUMPY_VERSION=1.26.4
PYOPENGL_VERSION=3.1.7
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="${MUJOCO_SIM_VENV:-${TMPDIR:-/tmp}/tacfilm-mujoco-sim}"
mode=run
server_args=()

while [ $# -gt 0 ]; do
    case "$1" in
        --venv) venv="$2"; shift 2 ;;
        --venv=*) venv="${1#--venv=}"; shift ;;
        --install-only) mode=install; shift ;;
        --print-python) mode=print; shift ;;
        -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) server_args+=("$1"); shift ;;
    esac
done

py="$venv/bin/python"
installed() {
    [ -x "$py" ] && "$py" - "$MUJOCO_VERSION" "$NUMPY_VERSION" "$PYOPENGL_VERSION" <<'PY' 2>/dev/null
import sys
from importlib.metadata import version
want = dict(zip(["mujoco", "numpy", "PyOpenGL"], sys.argv[1:]))
sys.exit(0 if all(version(k) == v for k, v in want.items()) else 1)
PY
}

if ! installed; then
    python="${PYTHON:-python3}"
    mkdir -p "$(dirname "$venv")"
    if ! "$python" -m venv "$venv" >&2; then
        echo "mujoco-sim.sh: cannot create a virtual environment at $venv with $python" >&2
        exit 3
    fi
    if ! "$py" -m pip install --disable-pip-version-check -q --retries 2 --timeout 20 \
        "mujoco==$MUJOCO_VERSION" "numpy==$NUMPY_VERSION" "PyOpenGL==$PYOPENGL_VERSION" >&2; then
        echo "mujoco-sim.sh: pip install mujoco==$MUJOCO_VERSION numpy==$NUMPY_VERSION PyOpenGL==$PYOPENGL_VERSION failed" >&2
        exit 3
    fi
    if ! installed; then
        echo "mujoco-sim.sh: the pinned packages are not importable from $venv" >&2
        exit 3
    fi
fi

case "$mode" in
    install) echo "mujoco-sim.sh: mujoco $MUJOCO_VERSION ready in $venv" >&2; exit 0 ;;
    print) echo "$py"; exit 0 ;;
esac

shared="${TACFILM_SHARED:-$repo/../shared}"
if [ ! -f "$shared/sim/fr3/fr3.xml" ]; then
    echo "mujoco-sim.sh: FR3 model not found at $shared/sim/fr3/fr3.xml (set TACFILM_SHARED)" >&2
    exit 4
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
exec "$py" "$repo/sim/mujoco/server.py" --fr3 "$shared/sim/fr3/fr3.xml" "${server_args[@]}"
