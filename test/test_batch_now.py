"""The real-time batching rule of a team_node (BatchDecider.request_now): a fix is
fused and decided with the fixes expected with it, and no one else waits."""
import types

import pytest

from wasser_agent import team_node
from wasser_agent.team_node import BatchDecider


class Node:
    """What the rule reads of an agent: nothing but its identity."""

    def __init__(self, name):
        self.name = name

    def __repr__(self):
        return self.name


class Recorder(BatchDecider):
    """Records each fuse_now batch instead of fusing and deciding."""

    def __init__(self, nodes):
        super().__init__(nodes)
        self.batches = []

    def fuse_now(self):
        queue, self.now_queue = list(self.now_queue.items()), {}
        self.batches.append([(node.name, fix.header.stamp.nanosec) for node, fix in queue])


def fix(stamp):
    return types.SimpleNamespace(header=types.SimpleNamespace(
        stamp=types.SimpleNamespace(sec=0, nanosec=stamp)))


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(team_node.time, 'monotonic', lambda: now[0])
    return now


def deliver(decider, node, stamp):
    """A fix callback as AgentNode._entry runs it: the fix, then settle."""
    decider.request_now(node, fix(stamp))
    decider.settle()


def test_fixes_of_one_instant_are_decided_together_once_seen_together(clock):
    a, b, c = Node('a'), Node('b'), Node('c')
    d = Recorder([a, b, c])
    # Nothing known yet: each fix is decided as it comes.
    for node in (a, b, c):
        deliver(d, node, 1)
    assert d.batches == [[('a', 1)], [('b', 1)], [('c', 1)]]
    # They came with one stamp: the next instant's fixes wait for each other.
    deliver(d, b, 2)
    deliver(d, a, 2)
    assert len(d.batches) == 3
    deliver(d, c, 2)
    assert d.batches[3:] == [[('b', 2), ('a', 2), ('c', 2)]]


def test_a_robot_on_its_own_clock_holds_no_one(clock):
    a, b, c = Node('a'), Node('b'), Node('c')
    d = Recorder([a, b, c])
    for stamp in (1, 2):
        deliver(d, a, stamp)
        deliver(d, b, stamp)
        deliver(d, c, 10 + stamp)     # its own stamps: expected by no one, expects no one
    batches = len(d.batches)
    deliver(d, c, 13)
    assert d.batches[batches:] == [[('c', 13)]]
    deliver(d, a, 3)
    assert len(d.batches) == batches + 1   # a waits for b, whose fixes came with its own
    deliver(d, b, 3)
    assert d.batches[batches + 1:] == [[('a', 3), ('b', 3)]]


def test_a_missing_fix_holds_the_others_no_longer_than_the_wait(clock):
    a, b = Node('a'), Node('b')
    d = Recorder([a, b])
    deliver(d, a, 1)
    deliver(d, b, 1)
    deliver(d, a, 2)           # b's fix of stamp 2 is lost
    d.settle()                 # the settle timer, before the wait is over
    assert d.batches[-1] == [('b', 1)]
    clock[0] += team_node.NOW_WAIT_S * 1.01
    d.settle()
    assert d.batches[-1] == [('a', 2)]
    # b, its last fix of stamp 1, is no longer expected with a's: a's next goes at once.
    deliver(d, a, 3)
    assert d.batches[-1] == [('a', 3)]


def test_a_second_fix_of_a_waiting_robot_sends_its_first_on(clock):
    a, b = Node('a'), Node('b')
    d = Recorder([a, b])
    deliver(d, a, 1)
    deliver(d, b, 1)
    deliver(d, a, 2)
    assert d.batches[-1] == [('b', 1)]     # a's of stamp 2 waits for b's
    deliver(d, a, 3)           # before b's came: one row per robot and call, so a's
    # fix of stamp 2 goes on, and that of stamp 3 (b's last is not of a's last stamp) too
    assert d.batches[-2:] == [[('a', 2)], [('a', 3)]]
    assert not d.now_queue
