"""Pytest configuration: make the pure-Python packages importable from the source tree."""
import pathlib
import signal
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in ('wasser_agent', 'wasser_sim', 'wasser_eval'):
    path = str(ROOT / 'src' / pkg)
    if path not in sys.path:
        sys.path.insert(0, path)

# A suite started in the background of a non-interactive shell (`.ci/run &`) inherits
# SIGINT ignored, and every process it starts would too (an ignored signal survives
# exec): the tests that stop a run with SIGINT need its default disposition.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def realtime(monkeypatch):
    """rclpy in this process on a private domain, its nodes started with lockstep:=false
    (the agents in real time)."""
    from rosproc import rclpy_in_process
    with rclpy_in_process(monkeypatch, ['--ros-args', '-p', 'lockstep:=false']):
        yield
