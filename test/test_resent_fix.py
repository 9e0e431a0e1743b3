"""A real-time agent in process, given a fix re-sent with the stamp of one it already
took (a bridge re-sends a robot's latest localization every period while it is fresh,
when its source is slower than the bridge): it predicts through that step instead of
fusing the one localization again, alone and in a team_node's batch; copies of a fix
the estimator refused do not keep its fix watchdog from stopping it."""
import numpy as np
import pytest

from wasser_agent import agent_node, team_node
from rosproc import fix_message

S = 1_000_000_000
DT = S // 30


def _fix(frame, stamp, x):
    return fix_message(frame, stamp, x, heading=0.3)


@pytest.fixture
def agent(realtime):
    """One real-time agent, alone in this process, never spun."""
    nodes, _ = team_node.build_team([0], batch=False)
    try:
        yield nodes[0]
    finally:
        nodes[0].destroy_node()


def _trace(batch: bool, stamps):
    """Robot 0's published belief covariance after each of its fixes at ``stamps``
    (robot 1, in the same process, gets a new fix each time), and the agents."""
    nodes, decider = team_node.build_team([0, 1], batch=batch)
    out = []
    try:
        agent = nodes[0]
        assert not agent.lockstep
        published = []
        agent.share_belief = lambda rid, b: published.append(b)
        for k, stamp in enumerate(stamps):
            for node in nodes:
                own = stamp if node is agent else stamps[0] + k * DT   # 1: always new
                # (a copy is the same fix: its values follow its stamp)
                x = 0.001 * (own - stamps[0]) / DT + node.robot_id
                node._on_fix(_fix(agent.frame_id, own, x))
                if decider is not None:
                    decider.settle()
            if decider is not None:
                decider.fuse_now()
            assert len(published) == k + 1, 'no decision on this fix'
            out.append(np.reshape(published[-1].covariance, (2, 2)))
        return out, nodes
    finally:
        for node in nodes:
            node.destroy_node()


@pytest.mark.parametrize('batch', [False, True], ids=['alone', 'batch'])
def test_a_resent_fix_is_predicted_through_not_fused_again(realtime, batch):
    t0 = 100 * S
    resent, nodes = _trace(batch, [t0, t0 + DT, t0 + DT, t0 + DT, t0 + 4 * DT])
    fresh, _ = _trace(batch, [t0, t0 + DT, t0 + 2 * DT, t0 + 3 * DT, t0 + 4 * DT])
    agent = nodes[0]
    assert agent.repeated_fixes == 2 and agent.rejected == 0
    # The steps it held predicted: the covariance grows by the process noise there,
    # where fusing the copies would have narrowed it as new fixes did.
    for k in (2, 3):
        assert np.all(np.linalg.eigvalsh(resent[k] - resent[k - 1]) > 0.0), k
        assert np.linalg.eigvalsh(fresh[k - 1] - fresh[k]).max() > 0.0, k
    # A new stamp is fused again.
    assert np.trace(resent[4]) < np.trace(resent[3])
    # Up to the first copy both runs are the same; robot 1 was never held.
    assert all(np.array_equal(a, b) for a, b in zip(resent[:2], fresh[:2]))
    assert nodes[1].repeated_fixes == 0


@pytest.mark.parametrize('refused', [False, True], ids=['used', 'refused'])
def test_copies_of_a_refused_fix_do_not_feed_the_fix_watchdog(agent, monkeypatch, refused):
    clock = [1000.0]
    monkeypatch.setattr(agent_node, '_wall', lambda: clock[0])
    frame, t0 = agent.frame_id, 100 * S
    agent._on_fix(_fix(frame, t0, 0.0))
    bad = _fix(frame, t0 + DT, 0.01)
    if refused:     # a covariance far beyond the gate, as from a lost localization
        bad.pose.covariance = [1e3 if k in (0, 7) else c
                               for k, c in enumerate(bad.pose.covariance)]
    # Its copies keep coming (the bridge re-sends it while fresh) past fix_timeout.
    for _ in range(int(3 * agent.fix_timeout * 30)):
        clock[0] += 1 / 30
        agent._on_fix(bad)
        agent._check_timeout()
    # A used fix's copies are held; a refused one's are gated (refused) again.
    copies = int(3 * agent.fix_timeout * 30)
    assert agent.rejected == (copies if refused else 0)
    assert agent.repeated_fixes == (0 if refused else copies - 1)
    # Stopped by the watchdog only when no fix was used for fix_timeout.
    assert agent._stopped_for_silence == refused


def test_another_fix_of_the_stamp_is_no_copy(agent):
    frame, t0 = agent.frame_id, 100 * S
    agent._on_fix(_fix(frame, t0, 0.0))
    agent._on_fix(_fix(frame, t0 + DT, 0.001))
    # A second publisher's fix of the same stamp: gated (here refused, 2 m off), not
    # held as a copy, and so are its copies (a refused fix's).
    agent._on_fix(_fix(frame, t0 + DT, 2.0))
    assert agent.rejected == 1 and agent.repeated_fixes == 0
    agent._on_fix(_fix(frame, t0 + DT, 2.0))
    assert agent.rejected == 2 and agent.repeated_fixes == 0
    # A used fix's copies are held, each stamped a period after the one before.
    stamps = []
    agent.share_belief = lambda rid, b: stamps.append(
        b.header.stamp.sec * S + b.header.stamp.nanosec)
    t2, dt = t0 + 2 * DT, agent._dt_ns      # the run's period
    for _ in range(3):          # as the bridge sends them: a period apart
        agent._on_fix(_fix(frame, t2, 0.002))
    agent._on_fix(_fix(frame, t2 + 3 * dt, 0.003))
    assert agent.rejected == 2 and agent.repeated_fixes == 2
    assert stamps == [t2 + k * dt for k in range(4)]


def test_copies_of_a_kidnapped_robots_fix_still_reset_its_estimator(agent):
    # Its localization jumped 2 m (the robot was carried off) and, as AMCL's, does not
    # update before the robot moves: the copies are refused again and again, until
    # gate_reset_after innovation refusals re-initialise the estimator from the fix.
    frame, t0 = agent.frame_id, 100 * S
    agent._on_fix(_fix(frame, t0, 0.0))
    for _ in range(agent.config.gate_reset_after + 2):
        agent._on_fix(_fix(frame, t0 + DT, 2.0))
    assert agent.core.estimator_resets == 1
    assert abs(agent.core.belief().mean[0] - 2.0) < 0.05
