# Source this file to get the Wasser environment: the project venv, the ROS wheels'
# prefix and the colcon install space.  Used by every script in this folder.
WASSER_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export WASSER_ROOT
# colcon's and venv's scripts read unset variables: relax nounset while sourcing them.
case $- in *u*) _wasser_nounset=1; set +u ;; *) _wasser_nounset= ;; esac
# shellcheck disable=SC1091
. "$WASSER_ROOT/.venv/bin/activate"
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
case ":${CMAKE_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" ;;
esac
if [ -f "$WASSER_ROOT/install/local_setup.bash" ]; then
    # shellcheck disable=SC1091
    . "$WASSER_ROOT/install/local_setup.bash"
fi
[ -n "$_wasser_nounset" ] && set -u
unset _wasser_nounset
