#!/usr/bin/env python3
"""Print the pinned lock (requirements.txt) of the running environment.

``pip freeze`` is not usable here: the ROS wheels bundle egg-info metadata of
their own (``action_msgs``, ``rclpy``, ...) that pip then lists as if they were
PyPI distributions. Only distributions that an installer put there (they have
an INSTALLER record) are kept.  Usage: .venv/bin/python scripts/freeze_requirements.py
"""
import importlib.metadata

SKIP = {'pip', 'setuptools', 'wheel'}


def main():
    pins = {}
    for dist in importlib.metadata.distributions():
        name = dist.metadata['Name']
        if dist.read_text('INSTALLER') is None or name.lower() in SKIP:
            continue
        pins[name.lower()] = f'{name}=={dist.version}'
    print('\n'.join(pins[k] for k in sorted(pins)))


if __name__ == '__main__':
    main()
