"""Two real processes exchange Belief messages over DDS and the values arrive intact."""
from rosproc import ros_processes


def test_belief_round_trip_between_two_processes(tmp_path):
    with ros_processes(tmp_path) as procs:
        assert procs.env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        talker = procs.python('talker', 'wasser_agent.belief_check_node',
                              '-p', 'role:=talk', '-p', 'robot_id:=7', '-p', 'count:=25')
        listener = procs.python('listener', 'wasser_agent.belief_check_node',
                                '-p', 'role:=listen', '-p', 'robot_id:=7', '-p', 'count:=25',
                                '-p', 'timeout:=40.0', expected_exit=True)
        rc = listener.popen.wait(timeout=60)
        assert rc == 0, procs.log_tail(listener) + '\n--- talker ---\n' + procs.log_tail(talker)
        assert 'all equal to those sent' in procs.log_tail(listener)
        assert talker.popen.poll() is None, 'talker died early:\n' + procs.log_tail(talker)
    # ProcessGroup.stop() ended (and reaped) the talker by PID.
    assert talker.popen.returncode is not None


def test_listener_rejects_a_wrong_robot(tmp_path):
    """The check can fail: a listener expecting another robot's pattern reports a mismatch."""
    with ros_processes(tmp_path) as procs:
        procs.python('talker', 'wasser_agent.belief_check_node',
                     '-p', 'role:=talk', '-p', 'robot_id:=3', '-p', 'count:=5')
        listener = procs.python('listener', 'wasser_agent.belief_check_node',
                                '-p', 'role:=listen', '-p', 'robot_id:=4', '-p', 'count:=5',
                                '-p', 'timeout:=20.0', expected_exit=True)
        assert listener.popen.wait(timeout=40) == 1
        assert 'differs from what was sent' in procs.log_tail(listener)
