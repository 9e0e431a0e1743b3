"""Agents in process under the run's e-stop (the simulator's or the bridge's latched
/wasser/estop_state): while it holds them they command zero and predict their robots
standing still, so the fixes of robots that stand still agree with their beliefs."""
import numpy as np
from rclpy.qos import QoSDurabilityPolicy
from std_msgs.msg import Bool

from wasser_agent import team_node
from wasser_msgs.msg import Detections
from rosproc import fix_message

POSES = {0: (-0.4, 0.0, 0.0), 1: (0.4, 0.0, np.pi)}     # facing each other, within R_s


def _fix(frame, robot, stamp):
    x, y, th = POSES[robot]     # 5 mm: a motion-capture-like fix
    return fix_message(frame, stamp, x, y, th, var=2.5e-5, heading_var=1e-4)


def _hold_still(engaged: bool, steps: int = 90):
    """Robots 0 and 1, whose fixes never move (their robots held, or standing still),
    under the e-stop ``engaged`` or not: robot 0's commands and |mean - fix| each step."""
    nodes, _ = team_node.build_team([0, 1], batch=False)
    cmds, errors = [], []
    try:
        act = nodes[0].act

        def recorded(step, d, report=True):
            out = act(step, d, report)
            cmds.append(out)
            return out
        nodes[0].act = recorded
        frame = nodes[0].frame_id
        for node in nodes:
            node._on_estop(Bool(data=engaged))
            det = Detections()
            det.header.frame_id, det.robot_id = frame, node.robot_id
            det.ids = [1 - node.robot_id]
            node._on_detections(det)
        for k in range(steps):
            for node in nodes:      # stamped now: the teammate's belief is current
                node._on_fix(_fix(frame, node.robot_id, node.get_clock().now().nanoseconds))
            errors.append(float(np.hypot(*(nodes[0].core.belief().mean - POSES[0][:2]))))
        return np.asarray(cmds), np.asarray(errors), nodes[0].rejected
    finally:
        for node in nodes:
            node.destroy_node()


def test_an_estopped_agent_commands_zero_and_predicts_its_robot_standing_still(realtime):
    cmds, errors, rejected = _hold_still(engaged=True)
    assert np.all(cmds == 0.0)
    assert rejected == 0 and errors.max() < 1e-9
    # Not held, the same agent drives toward robot 1: predicting that motion from fixes
    # that do not move puts its belief millimetres off them.
    free, drift, _ = _hold_still(engaged=False)
    assert free[5:, 0].min() > 0.05
    assert drift[-30:].min() > 1e-3


def test_the_agents_follow_the_estop_state_the_simulator_and_the_bridge_publish(realtime):
    from wasser_sim.launch import ESTOP_STATE_TOPIC
    nodes, _ = team_node.build_team([0], batch=False)
    try:
        sub = [s for s in nodes[0].subscriptions if s.topic_name == ESTOP_STATE_TOPIC]
        assert len(sub) == 1 and sub[0].msg_type is Bool
        assert sub[0].qos_profile.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL
    finally:
        nodes[0].destroy_node()
