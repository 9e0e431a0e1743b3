"""Several lockstep agents in one process (wasser_agent.team_node), wired as the
team_node spins them and driven in process: an agent whose decision waits in the
process's batch does not begin its next step before that decision is made."""
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped

from wasser_agent import team_node
from wasser_agent.stamps import time_msg, yaw_quaternion
from wasser_msgs.msg import Detections
from rosproc import rclpy_in_process

S = 1_000_000_000
IDS = [0, 1, 2]      # in this process; robot 3 of the team of 10 elsewhere, and silent
POSES = {0: (0.0, 0.0, 0.0), 1: (0.45, 0.1, 1.0), 2: (0.2, -0.4, -2.0)}
SEES = {0: [1, 2, 3], 1: [0, 2], 2: [0, 1]}


def _fix(frame, robot, step):
    x, y, th = POSES[robot]
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = time_msg(100 * S + step * S // 30), frame
    fix.pose.pose.position.x, fix.pose.pose.position.y = x + 0.01 * step, y
    fix.pose.pose.orientation.z, fix.pose.pose.orientation.w = yaw_quaternion(th)
    cov = [0.0] * 36
    cov[0] = cov[7] = 1e-4
    cov[35] = 1e-3
    fix.pose.covariance = cov
    return fix


def _detections(frame, robot, step, sees):
    det = Detections()
    det.header.stamp, det.header.frame_id = time_msg(100 * S + step * S // 30), frame
    det.robot_id, det.step, det.ids = robot, step, sees
    return det


@pytest.fixture
def rclpy_domain(monkeypatch):
    with rclpy_in_process(monkeypatch):
        yield


def _run(monkeypatch, late: bool):
    """Steps 1 and 2 of robots 0-2, robot 0 waiting at step 1 for silent robot 3 until
    its timeout. ``late``: robots 1 and 2 get their step-2 inputs while their step-1
    decisions still wait in the batch for robot 0 (as after the simulator's command
    timeout); else after them. Returns each robot's (step, v, omega) decisions and its
    belief after them."""
    clock = [1000.0]
    monkeypatch.setattr(team_node.time, 'monotonic', lambda: clock[0])
    nodes, decider = team_node.build_team(IDS)
    made = {i: [] for i in IDS}
    try:
        for node in nodes:
            act = node.act

            def recorded(step, d, report=True, act=act, rid=node.robot_id):
                out = act(step, d, report)
                made[rid].append((step, *out))
                return out
            node.act = recorded
        frame = nodes[0].frame_id

        def deliver(robot, step, sees):
            nodes[robot]._on_detections(_detections(frame, robot, step, sees))
            nodes[robot]._on_fix(_fix(frame, robot, step))
            decider.settle()

        for i in IDS:
            deliver(i, 1, SEES[i])
        assert nodes[0]._pending is not None and decider.queue     # 0 waits for 3
        if late:
            for i in (1, 2):
                deliver(i, 2, SEES[i])
            clock[0] += 1.0             # past the fuse wait: nothing queued fuses early
            decider.settle()
            assert all(nodes[i]._deciding for i in (1, 2))
            assert not decider.fuse_queue
        nodes[0]._try_finish_step(force=True)      # its neighbour timeout
        decider.settle()
        if not late:
            for i in (1, 2):
                deliver(i, 2, SEES[i])
        deliver(0, 2, [1, 2])
        clock[0] += 1.0
        decider.settle()
        assert not decider.queue and not decider.fuse_queue
        return made, {n.robot_id: (n.core.belief().mean.tolist(), n.core.belief().cov.tolist())
                      for n in nodes}
    finally:
        for node in nodes:
            node.destroy_node()


def test_a_step_waits_for_its_previous_decision_in_the_batch(rclpy_domain, monkeypatch):
    on_time = _run(monkeypatch, late=False)
    late = _run(monkeypatch, late=True)
    assert {i: [s for s, _, _ in steps] for i, steps in late[0].items()} == \
        {i: [1, 2] for i in IDS}
    # The same decisions and beliefs, bit for bit: each step fused after the previous
    # one's decision and predict.
    assert late == on_time
    # (robot 0 is held still by robot 3, detected and never heard from; the others move)
    assert all(v != 0.0 for i in (1, 2) for _, v, _ in on_time[0][i])


def test_build_team_wires_the_agents_as_the_team_node_spins_them(rclpy_domain):
    nodes, decider = team_node.build_team(IDS)
    try:
        assert [n.robot_id for n in nodes] == IDS
        kernel = nodes[0].core.kernel
        assert all(n.core.kernel is kernel and n.batch is decider for n in nodes)
        assert all(n.local_board is nodes[0].local_board for n in nodes)
        # Robot 3 is elsewhere: the beliefs are not held back for the commands.
        assert all(n.outbox is None for n in nodes)
    finally:
        for node in nodes:
            node.destroy_node()
