"""Linters as tests: the Python tree stays flake8-clean."""
import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_flake8_clean():
    targets = ['src', 'test', 'scripts']
    extra = [str(p) for p in (ROOT / 'scripts').iterdir()
             if p.is_file() and p.read_text(errors='ignore').startswith('#!/usr/bin/env python')]
    result = subprocess.run([sys.executable, '-m', 'flake8', *targets, *extra], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


def _imports(path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module.split('.')[0]


def test_only_nodes_import_rclpy():
    """Pure core, thin node: only ``*_node.py`` (and ``ros_*.py`` helpers) import rclpy.

    The maths (beliefs, laws, QPs, world, metrics) then stays testable and
    benchmarkable alone.
    """
    modules = sorted((ROOT / 'src').glob('wasser_*/wasser_*/*.py'))
    assert len(modules) >= 3
    offenders = [str(p.relative_to(ROOT)) for p in modules
                 if not (p.stem.endswith('_node') or p.stem.startswith('ros_'))
                 and 'rclpy' in set(_imports(p))]
    assert not offenders, f'these modules import rclpy but are not nodes: {offenders}'
