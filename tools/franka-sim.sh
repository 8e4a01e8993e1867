#!/usr/bin/env bash
# Installs franka-sim (a MuJoCo FR3 speaking the FCI v10 protocol) into its own virtual
# environment and runs it in the foreground, listening on 127.0.0.1 only.
#
#   tools/franka-sim.sh [--venv DIR] [--install-only] [SERVER-ARGS...]
#
#   --venv DIR       where the virtual environment lives (default: $FRANKA_SIM_VENV, else
#                    ${TMPDIR:-/tmp}/tacfilm-franka-sim); reused when it already holds the
#                    pinned version
#   --install-only   install, then exit without starting the server
#   FRANKA_SIM_RAW_MODEL=1  run the shared model without the armature fix (see below)
#   SERVER-ARGS      passed on to the server (e.g. --port 1347, --enforce-motion-limits);
#                    --physics mujoco and --no-gripper are always given
#
# The arm model comes from $TACFILM_SHARED/sim/fr3/fr3.xml ($TACFILM_SHARED defaults to
# ../shared beside the repository), because the simulator's default model is downloaded on
# first use and these machines reach no host but the package registries.
#
# The server's own `run-franka-sim-server` binds 0.0.0.0 and offers no flag to change that for
# a single arm, so this script starts the same server class through its Python API with the
# host set to the loopback address.
#
# Exit codes: 0 clean stop, 3 install failed, 4 model missing, other: the server's own.
set -euo pipefail

FRANKA_SIM_VERSION=1.1.7
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="${FRANKA_SIM_VENV:-${TMPDIR:-/tmp}/tacfilm-franka-sim}"
install_only=0
server_args=()

while [ $# -gt 0 ]; do
    case "$1" in
        --venv) venv="$2"; shift 2 ;;
        --venv=*) venv="${1#--venv=}"; shift ;;
        --install-only) install_only=1; shift ;;
        -h|--help) sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) server_args+=("$1"); shift ;;
    esac
done

shared="${TACFILM_SHARED:-$repo/../shared}"
mjcf="$shared/sim/fr3/fr3.xml"
if [ "$install_only" = 0 ] && [ ! -f "$mjcf" ]; then
    echo "franka-sim.sh: FR3 model not found at $mjcf (set TACFILM_SHARED)" >&2
    exit 4
fi

py="$venv/bin/python"
installed() {
    [ -x "$py" ] && "$py" - "$FRANKA_SIM_VERSION" <<'EOF' 2>/dev/null
import sys
from importlib.metadata import version
sys.exit(0 if version("franka-sim") == sys.argv[1] else 1)
EOF
}

if ! installed; then
    python="${PYTHON:-python3}"
    mkdir -p "$(dirname "$venv")"
    # A venv of its own: the simulator pins numpy 1.26 and mujoco 3.2.7.
    if ! "$python" -m venv "$venv" >&2; then
        echo "franka-sim.sh: cannot create a virtual environment at $venv with $python" >&2
        exit 3
    fi
    if ! "$py" -m pip install --disable-pip-version-check -q --retries 2 --timeout 20 "franka-sim==$FRANKA_SIM_VERSION" >&2; then
        echo "franka-sim.sh: pip install franka-sim==$FRANKA_SIM_VERSION failed" >&2
        exit 3
    fi
    if ! installed; then
        echo "franka-sim.sh: franka-sim==$FRANKA_SIM_VERSION is not importable from $venv" >&2
        exit 3
    fi
fi

if [ "$install_only" = 1 ]; then
    echo "franka-sim.sh: franka-sim $FRANKA_SIM_VERSION ready in $venv" >&2
    exit 0
fi

# The offline model was compiled from the URDF, which carries no joint armature (rotor
# inertia). Without it the simulator's joint servo (KD 200 Nm·s/rad on a wrist of ~0.005 kg·m²,
# at 1 ms) is unstable: the wrist joints chatter at ~3 rad/s and settle up to 0.3 rad off
# their targets. The arm joints get the armature MuJoCo Menagerie's FR3 uses (0.1 kg·m²) in a
# copy next to the venv; a model that already has armature is used as it is, and
# FRANKA_SIM_RAW_MODEL=1 forces the unmodified one.
if [ "${FRANKA_SIM_RAW_MODEL:-0}" != 1 ] && ! grep -q 'armature=' "$mjcf"; then
    model_dir="$(cd "$(dirname "$mjcf")" && pwd)"
    patched="$venv/fr3-model/fr3.xml"
    mkdir -p "$(dirname "$patched")"
    sed -E -e "s#meshdir=\"meshes/\"#meshdir=\"$model_dir/meshes/\"#" \
        -e '/<joint name="fr3_joint[1-7]"/ s#[[:space:]]*/>$# armature="0.1"/>#' \
        "$mjcf" > "$patched.tmp"
    mv "$patched.tmp" "$patched"
    echo "franka-sim.sh: using $patched ($mjcf with joint armature 0.1)" >&2
    mjcf="$patched"
fi

export FR3_MJCF="$mjcf"
# `exec` so that the caller's process id is the server's: killing it ends the simulator.
exec "$py" - --physics mujoco --no-gripper "${server_args[@]}" <<'EOF'
import logging
import sys

from franka_sim import FrankaSimServer, run_server

logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
sys.argv[0] = "franka-sim.sh"
args = run_server.build_parser().parse_args()
try:
    run_server.validate_args(args)
    if args.mobile_duo:
        raise ValueError("--mobile-duo is not served by this script")
except ValueError as error:
    print(f"franka-sim.sh: {error}", file=sys.stderr)
    sys.exit(2)

# The same construction as run_server.run_single_arm, with the listener on loopback.
server = FrankaSimServer(
    host="127.0.0.1",
    port=args.port,
    enable_vis=args.vis,
    urdf_path=args.urdf,
    enable_gripper=not args.no_gripper,
    gripper_physics=args.gripper_physics,
    gripper_object_width=run_server.gripper_object_width_setting(args),
    physics=args.physics,
    enforce_comm_constraints=run_server.comm_constraints_setting(args),
    enforce_motion_limits=run_server.motion_limits_setting(args),
    joint_discontinuity_scale=args.joint_discontinuity_scale,
)
try:
    server.start()
except KeyboardInterrupt:
    pass
finally:
    run_server._shutdown(server)
EOF
