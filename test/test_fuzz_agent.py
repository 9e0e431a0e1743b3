"""A live agent flooded with garbage: never a bad command, never a crash, each cause counted."""
import json
import math
import pathlib
import sys

import numpy as np

from rosproc import ros_processes
from wasser_agent.inputs import (check_covariance, check_stamp, clean_detections,
                                 inflate_for_age)

NODES = pathlib.Path(__file__).resolve().parent / 'nodes'


def test_agent_survives_ten_thousand_fuzzed_messages(tmp_path):
    with ros_processes(tmp_path) as procs:
        agent = procs.python('agent', 'wasser_agent.agent_node', '-r', '__ns:=/robot_0',
                             '-p', 'robot_id:=0', '-p', 'n_robots:=3', '-p', 'lockstep:=false',
                             '-p', 'use_sim_time:=false')
        fuzzer = procs.start('fuzzer', [sys.executable, str(NODES / 'fuzz_agent.py'), '12000'],
                             expected_exit=True)
        assert fuzzer.popen.wait(timeout=180) == 0, procs.log_tail(fuzzer)
        assert agent.popen.poll() is None, 'agent died:\n' + procs.log_tail(agent)
        log = open(fuzzer.log_path).read()
        result = json.loads([line for line in log.splitlines() if line.startswith('{')][-1])
        agent_log = open(agent.log_path).read()
    sent = result['sent']
    assert sent['bad_beliefs'] + sent['good_beliefs'] >= 10000
    cmds = np.asarray(result['cmds'], float)
    assert len(cmds) >= 0.5 * sent['fixes'], (len(cmds), sent)
    assert np.all(np.isfinite(cmds))
    assert np.all(np.abs(cmds[:, 0]) <= 0.2 + 1e-12)
    assert np.all(np.abs(cmds[:, 1]) <= 3.6 + 1e-12)
    # Bad input was rejected and counted (QoS may drop some under the flood).
    assert result['rejected'] >= 0.5 * (sent['bad_beliefs'] * 7 / 9 + sent['bad_fixes'])
    for reason in ('asymmetric covariance', 'another publisher uses this robot id',
                   'unknown robot id', 'wrong frame', 'stamp in the future',
                   'fix in the wrong frame', 'invalid detection ids'):
        assert reason in agent_log, reason


def test_input_checks_name_the_cause():
    assert check_covariance([1, 0, 0, 1]) is None
    assert check_covariance([1, 0.1, 0.2, 1]) == 'asymmetric covariance'
    assert check_covariance([1, 2, 2, 1]) == 'covariance not positive definite'
    assert check_covariance([math.nan, 0, 0, 1]) == 'non-finite covariance'
    assert check_stamp(5, 6, 10) == 'stamp out of order'
    assert check_stamp(int(3e9), None, int(1e9)) == 'stamp in the future'
    assert check_stamp(7, 6, 10) is None
    assert clean_detections([3, 0, 3, 9, 1], own_id=1, n_robots=4) == ([0, 3], 3)
    grown = inflate_for_age(np.eye(2) * 1e-4, 2.0, 0.2)
    assert np.allclose(grown, np.eye(2) * (1e-4 + 0.16))
