"""Pytest configuration: make the pure-Python packages importable from the source tree."""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in ('wasser_agent', 'wasser_sim', 'wasser_eval'):
    path = str(ROOT / 'src' / pkg)
    if path not in sys.path:
        sys.path.insert(0, path)
