"""Run a team on real robots: the bridge in the simulator's place, agents and recorder as ever.

What ``scripts/wasser run --backend bridge --robots-file FILE`` calls.  The agents
are started exactly as :func:`wasser_sim.team.run_team` starts them in real-time
mode (same ``agents.yaml``, ``lockstep:=false``, ``use_sim_time`` on the bridge's
``/clock``); the bridge replaces the simulator and runs for ``duration_s``.  The
team size, step, sensing range and velocity limits come from the robots file
(:func:`wasser_sim.bridge.bridge_scenario`), so that the recorded scenario, the
agents and the bridge agree.

Discovery: on a reserved private domain (``domain_id`` None) it stays on the
loopback, as a simulated run does (tests, a fake fleet); with the robots'
``domain_id`` it uses the network, where real robots are.
"""
import contextlib
import os
import shutil
import sys
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

from wasser_sim.bridge import BridgeConfig, bridge_scenario, load_robots_file, recorded_topics
from wasser_sim.launch import (RECORD_TOPICS, DomainReservation, Managed, ProcessGroup,
                               monitor_topics, ros_env)
from wasser_sim.run_registry import RunRecord
from wasser_sim.scenario import Scenario
from wasser_sim.team import (_DONE_RE, RunError, RunResult, StepLog, _monitor_file,
                             _params_file, _watch, prepare_run_dir, start_agents,
                             start_monitor)

__all__ = ['BridgeRun', 'RunError', 'prepare_bridge_run', 'run_bridge_team',
           'start_bridge_team']


@dataclass
class BridgeRun:
    """A bridge run's settings, written to its output folder before any process starts."""

    scenario: Scenario        # as run: team, dt, steps and limits from the robots file
    config: BridgeConfig
    out_dir: str
    robots_file: str          # the copy in out_dir
    agents_file: str          # agents.yaml
    scenario_yaml: str
    bag: Optional[str]        # where the recorder writes (None: not recorded)
    notes: List[str]          # scenario fields the robots file changed
    topics: List[str]         # what the recorder records


def prepare_bridge_run(scenario: Scenario, robots_file: str, out_dir: str, *,
                       duration_s: float, record: bool = True,
                       record_topics: Sequence[str] = ()) -> BridgeRun:
    """Validate the robots file and write the run folder (scenario, agents, robots files).

    The recorder records the run's topics and the robots file's
    (:func:`wasser_sim.bridge.recorded_topics`) plus ``record_topics``.

    Raises
    ------
    wasser_sim.bridge.BridgeConfigError
        For a bad robots file, naming the field.
    RunError
        When ``out_dir`` already holds a bag.
    """
    config = load_robots_file(robots_file)
    scenario, notes = bridge_scenario(scenario, config, duration_s)
    bag_dir, scenario_yaml, agents_file = prepare_run_dir(scenario, out_dir, record)
    robots_copy = os.path.join(out_dir, 'robots.yaml')
    if os.path.abspath(robots_file) != os.path.abspath(robots_copy):
        shutil.copyfile(robots_file, robots_copy)
    return BridgeRun(scenario, config, out_dir, robots_copy, agents_file, scenario_yaml,
                     bag_dir if record else None, notes,
                     recorded_topics(config, record_topics))


def start_bridge_team(group: ProcessGroup, run: BridgeRun, *,
                      extra_processes: Optional[Sequence[Tuple[str, List[str]]]] = None,
                      start_timeout: float = 60.0,
                      monitor_file: Optional[str] = None) -> Dict[str, Managed]:
    """Start the recorder, one agent per robot, ``extra_processes`` and then the bridge.

    Parameters
    ----------
    group : ProcessGroup
        Where the processes go (its environment picks the ROS domain).
    run : BridgeRun
        From :func:`prepare_bridge_run`.
    extra_processes : sequence of (name, argv), optional
        Started after the agents and before the bridge, in the same environment
        (a fake fleet in tests; robot drivers one wants ended with the run).
    start_timeout : float
        The bridge gives up (exit 2, saying what is missing) when the team is
        not connected after this [s].
    monitor_file : str, optional
        Start the monitor (:mod:`wasser_eval.monitor_node`), which the bridge
        waits for as it would for the recorder, and which summarizes the run here.

    Returns
    -------
    dict
        Every process started, by name: ``recorder``, ``monitor``, ``robot_<i>``,
        the extra ones, ``bridge`` (the one expected to exit, after the last step).
    """
    started = {}
    if run.bag is not None:
        started['recorder'] = group.python(
            'recorder', 'wasser_eval.recorder_node', '--params-file',
            _params_file(run.out_dir, 'recorder', output=run.bag,
                         scenario_yaml=run.scenario_yaml, topics=run.topics))
    if monitor_file:
        started['monitor'] = start_monitor(group, run.out_dir, run.scenario_yaml, monitor_file)
    started.update(start_agents(group, run.scenario.n_robots, run.agents_file, lockstep=False))
    for name, argv in extra_processes or ():
        started[name] = group.start(name, list(argv))
    started['bridge'] = group.python(
        'bridge', 'wasser_sim.bridge_node', '--params-file',
        _params_file(run.out_dir, 'bridge', robots_file=run.robots_file,
                     scenario_yaml=run.scenario_yaml, steps=run.scenario.steps,
                     expected_subscribers=1 + (run.bag is not None) + bool(monitor_file),
                     unwatched_topics=sorted(set(RECORD_TOPICS) - set(monitor_topics(False)))
                     if monitor_file else [''],
                     start_timeout=float(start_timeout)),
        expected_exit=True)
    return started


@contextlib.contextmanager
def _bridge_stopped_first(group: ProcessGroup):
    """On an interruption, stop the bridge alone before the group stops the rest.

    The bridge sends every robot zero as it stops, and the recorder must still be
    recording then: stopped together, the recorder closed its bag first and the
    robots' last recorded commands were not zero.
    """
    try:
        yield
    except KeyboardInterrupt:
        for m in [m for m in group.procs if m.name == 'bridge']:
            group.stop(m)
        raise


def run_bridge_team(scenario: Scenario, robots_file: str, out_dir: str, *, duration_s: float,
                    record: bool = True, progress: bool = True,
                    domain_id: Optional[int] = None,
                    extra_processes: Optional[Sequence[Tuple[str, List[str]]]] = None,
                    localhost_only: Optional[bool] = None,
                    record_topics: Sequence[str] = (), start_timeout: float = 60.0,
                    timeout_s: Optional[float] = None, grace_s: float = 5.0,
                    monitor: bool = False) -> RunResult:
    """Run ``scenario`` on the robots of ``robots_file`` for ``duration_s`` seconds.

    Parameters
    ----------
    extra_processes : sequence of (name, argv), optional
        Started with the team and ended with it (see :func:`start_bridge_team`).
    localhost_only : bool, optional
        Keep discovery on the loopback; default: only when ``domain_id`` is None.
    record_topics : sequence of str
        Recorded besides the run's and the robots file's topics.
    monitor : bool
        Summarize the run with the monitor (meant for runs without a bag), as
        :func:`wasser_sim.team.run_team` does; the run folder's ``run.json`` names
        the run's domain, processes and e-stop topic while it lives.

    Raises
    ------
    wasser_sim.bridge.BridgeConfigError
        For a bad robots file (before any process starts).
    RunError
        When a process dies, the team does not connect within ``start_timeout``
        (the message says what was missing), or the run overruns ``timeout_s``
        (default: ``start_timeout`` + 1.5 ``duration_s`` + 30 s).
    """
    run = prepare_bridge_run(scenario, robots_file, out_dir, duration_s=duration_s,
                             record=record, record_topics=record_topics)
    if progress:
        for note in run.notes:
            sys.stderr.write(f'run: bridge: {note}\n')
    local = (domain_id is None) if localhost_only is None else localhost_only
    monitor_file = _monitor_file(out_dir) if monitor else None
    reservation = DomainReservation(domain_id)
    group = ProcessGroup(env=ros_env(reservation.domain_id, localhost_only=local),
                         log_dir=os.path.join(out_dir, 'logs'), grace_s=grace_s)
    registry = RunRecord(out_dir, group.env, backend='bridge', mode='realtime',
                         n_robots=run.scenario.n_robots, steps=run.scenario.steps,
                         estop_topic=run.config.estop_topic or None)
    group.on_start = lambda m: registry.add_process(m.name, m.pid)
    limit = timeout_s if timeout_s is not None else start_timeout + 1.5 * duration_s + 30.0
    t0 = time.monotonic()
    state = 'failed'
    try:
        with group, _bridge_stopped_first(group):
            bridge = start_bridge_team(group, run, extra_processes=extra_processes,
                                       start_timeout=start_timeout,
                                       monitor_file=monitor_file)['bridge']
            log = StepLog(bridge.log_path)
            _watch(group, bridge, run.scenario.steps, t0, limit, progress, log=log,
                   realtime_dt=run.scenario.dt)
            wall = time.monotonic() - t0
            with open(bridge.log_path, 'rb') as handle:
                done = _DONE_RE.findall(handle.read())
            stepping = float(done[-1][1]) if done else float('nan')
            group.stop()
        state = 'finished'
    except KeyboardInterrupt:
        state = 'interrupted'
        if progress:
            sys.stderr.write('\nrun: interrupted; stopping every process (robots to zero)\n')
        group.stop()
        raise
    finally:
        registry.close(state)
        reservation.release()
    return RunResult(out_dir, run.bag, run.scenario.steps, wall, reservation.domain_id,
                     stepping, step_times=log.step_times, monitor=monitor_file)
