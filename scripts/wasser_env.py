"""Re-enter the project environment (scripts/env.sh) before running a script.

Scripts that start ROS processes need the venv, the ROS wheels and the colcon install
space in the environment their children inherit, not just on their own sys.path.
"""
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def reexec_in_env():
    """Re-run the calling script inside scripts/env.sh unless already there."""
    if os.environ.get('WASSER_ROOT') == str(ROOT) and os.environ.get('VIRTUAL_ENV'):
        return
    if not (ROOT / '.venv' / 'bin' / 'python').exists():
        sys.exit(f'{pathlib.Path(sys.argv[0]).name}: the workspace is not set up; '
                 'run scripts/setup first')
    script = f'. "{ROOT}/scripts/env.sh" && exec python "$0" "$@"'
    os.execvp('bash', ['bash', '-c', script, str(pathlib.Path(sys.argv[0]).resolve()),
                       *sys.argv[1:]])
