#!/usr/bin/env python3
"""Point the ROS wheels' exported CMake files at this interpreter.

The ros-jazzy wheels are built in a manylinux image whose Python lives under
/opt/python/cp311-cp311; their exported CMake targets keep that include dir and
site-packages, so building a message package against them fails. This rewrites
those paths, in place and idempotently, to the running interpreter's own.
Usage: fix_wheel_cmake.py VENV_PREFIX. Prints how many files it changed.
"""
import pathlib
import sys
import sysconfig

BUILD_ROOT = '/opt/python/cp311-cp311'


def main(prefix: str) -> int:
    share = pathlib.Path(prefix) / 'share'
    paths = sysconfig.get_paths()
    site = paths['purelib']
    replacements = [
        (f'{BUILD_ROOT}/include/python3.11', paths['include']),
        (f'{BUILD_ROOT}/lib/python3.11/site-packages', site),
    ]
    changed = 0
    for path in share.rglob('*.cmake'):
        text = path.read_text()
        if BUILD_ROOT not in text:
            continue
        new = text
        for old, repl in replacements:
            new = new.replace(old, repl)
        if new != text:
            path.write_text(new)
            changed += 1
    print(f'fix_wheel_cmake: rewrote {changed} CMake file(s) under {share}')
    return 0


if __name__ == '__main__':
    if len(sys.argv) != 2:
        sys.exit('usage: fix_wheel_cmake.py VENV_PREFIX')
    sys.exit(main(sys.argv[1]))
