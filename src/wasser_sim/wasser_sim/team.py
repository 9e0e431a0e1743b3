"""Run a team: the simulator, one agent process per robot and the recorder.

This is what ``scripts/wasser run`` calls. Every process is started by PID on
a reserved ROS domain, watched while the run goes, and stopped at the end, on
Ctrl-C or when any of them dies (SIGTERM, then SIGKILL after a grace period).
"""
import dataclasses
import os
import re
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import yaml

from wasser_agent.agent_core import AgentConfig
from wasser_agent.process_cpu import read_cpu_lines
from wasser_sim.launch import (TEAM_TRUTH_TOPIC, DomainReservation, ProcessGroup,
                               agent_parameters_yaml, discovery_port, monitor_topics, ros_env,
                               with_discovery_server, write_discovery_profiles)
from wasser_sim.latency import read_latency
from wasser_sim.run_registry import RunRecord
from wasser_sim.scenario import Scenario, agent_config, with_formation_slots
from wasser_sim.world import World

_STEP_RE = re.compile(rb'step (\d+)/(\d+)')
#: The belief relay's topic (wasser_agent.belief_relay_node.TEAM_BELIEFS_TOPIC; not
#: imported, so that starting a run does not load rclpy here).
TEAM_BELIEFS_TOPIC = '/wasser/team_beliefs'
#: Most agent processes a run starts by default (see run_team's agents_per_process).
MAX_AGENT_PROCESSES = 24
#: Most processes a run leaves to loopback simple discovery (``discovery='auto'``):
#: Fast DDS found at most 32 participants on one host that way; above, a server.
LOOPBACK_MAX_PROCESSES = 28
#: ``discovery`` values besides ``HOST:PORT`` (an outside server, several hosts).
DISCOVERY_MODES = ('auto', 'server', 'simple')
_DONE_RE = re.compile(rb'done: (\d+) steps in ([0-9.]+) s')
#: A simulator or bridge log line that times a step: ``[INFO] [<wall s>] [node]: ...``
#: with ``team connected ...; step 0``, ``step k/N (...)`` or ``done: k steps ...``.
_TIMED_STEP_RE = re.compile(rb'^\[\w+\] \[(\d+(?:\.\d+)?)\] \[[^\]]*\]: '
                            rb'(?:team connected .*; step (0)$|step (\d+)/|done: (\d+) steps)')
#: The monitor's summary in the run folder (wasser_eval.run_summary's format).
MONITOR_FILE = 'monitor.json'
#: Real-time mode warns when a window of steps runs below this fraction of 1/dt.
REALTIME_FRACTION = 0.95


class RunError(RuntimeError):
    """A run could not complete; the message says which process and why."""


@dataclass
class RunResult:
    """Where a run left its outputs and how fast it went."""

    out_dir: str
    bag: Optional[str]
    steps: int
    wall_s: float            # whole run, start-up and discovery included [s]
    domain_id: int
    stepping_s: float = float('nan')   # from step 0 to the last step [s]
    faults: List[str] = field(default_factory=list)   # agents that died (tolerated)
    #: (step, wall time [s]) from the simulator's or bridge's log: step 0, every 100th, last.
    step_times: List[Tuple[int, float]] = field(default_factory=list)
    monitor: Optional[str] = None      # the monitor's summary file (runs without a bag)
    #: From the command (``t_command``) to step 0 [s]; NaN when step 0 was not logged.
    ready_s: float = float('nan')
    discovery: str = 'simple'          # 'simple', or the discovery server's HOST:PORT
    agent_processes: int = 0
    processes: int = 0                 # every process of the run, a local server included
    #: The agent processes' CPU time per decision (one robot's step), from the logs of
    #: the ``cpu_processes`` that logged it (wasser_agent.process_cpu) [ms]; NaN: none.
    agent_cpu_ms: float = float('nan')
    cpu_processes: int = 0
    #: Real time: the simulator's fix -> cmd_vel median and 95th percentile [ms], and
    #: the fraction of its fixes whose answers it could time (wasser_sim.latency).
    latency_ms: float = float('nan')
    latency_p95_ms: float = float('nan')
    fixes_answered: float = float('nan')

    @property
    def steps_per_s(self) -> float:
        """Steps per second of simulation proper (start-up excluded)."""
        return self.steps / self.stepping_s if self.stepping_s > 0 else float('nan')

    @property
    def rate_windows(self) -> List[Tuple[int, int, float]]:
        """(first step, last step, steps per second) between logged steps."""
        return rate_windows(self.step_times)

    @property
    def timed_steps_per_s(self) -> float:
        """Steps per second from step 0 to the last logged step, by the log's clock."""
        if len(self.step_times) < 2:
            return float('nan')
        (k0, t0), (k1, t1) = self.step_times[0], self.step_times[-1]
        return (k1 - k0) / (t1 - t0) if t1 > t0 else float('nan')


def rate_windows(step_times) -> List[Tuple[int, int, float]]:
    """Steps per second between consecutive ``(step, wall time [s])`` points."""
    out = []
    for (k0, t0), (k1, t1) in zip(step_times, step_times[1:]):
        if k1 > k0 and t1 > t0:
            out.append((k0, k1, (k1 - k0) / (t1 - t0)))
    return out


class StepLog:
    """Follow a simulator's (or bridge's) log: the latest step, and timed steps.

    Reads only what was appended since the last call, so a long run's log is never
    re-read.
    """

    def __init__(self, path: str):
        self.path = path
        self._offset = 0
        self._rest = b''
        self.last_step = -1
        self.step_times: List[Tuple[int, float]] = []

    def poll(self) -> List[Tuple[int, float]]:
        """Read new lines; return the timed steps among them."""
        if not self.path:
            return []
        try:
            with open(self.path, 'rb') as handle:
                handle.seek(self._offset)
                data = handle.read()
        except OSError:
            return []
        self._offset += len(data)
        lines = (self._rest + data).split(b'\n')
        self._rest = lines.pop()
        new = []
        for line in lines:
            progress = _STEP_RE.findall(line)
            if progress:
                self.last_step = int(progress[-1][0])
            timed = _TIMED_STEP_RE.match(line.rstrip(b'\r'))
            if timed:
                k = int(next(g for g in timed.groups()[1:] if g is not None))
                new.append((k, float(timed.group(1))))
        self.step_times += new
        return new


def _progress(done: int, total: int, t0: float, stream=sys.stderr):
    width = 30
    frac = done / total if total else 1.0
    bar = '#' * int(width * frac) + '-' * (width - int(width * frac))
    rate = done / max(time.monotonic() - t0, 1e-9)
    stream.write(f'\rrun: [{bar}] {done}/{total} steps ({rate:.0f}/s)')
    stream.flush()


def run_team(scenario: Scenario, out_dir: str, *, mode: str = 'lockstep',
             record: bool = True, domain_id: Optional[int] = None, progress: bool = True,
             command_timeout: float = 5.0, timeout_s: Optional[float] = None,
             grace_s: float = 5.0, tolerate_agent_faults: bool = False,
             agent_params: Optional[dict] = None,
             agents_per_process: Optional[int] = None, monitor: bool = False,
             viz: bool = True, foxglove_port: Optional[int] = None,
             discovery: str = 'auto', t_command: Optional[float] = None,
             belief_relay: bool = False) -> RunResult:
    """Run ``scenario`` through the ROS system and return where the bag is.

    With ``tolerate_agent_faults`` an agent that dies is reported in
    ``RunResult.faults`` and the run goes on (the simulator stops its robot);
    otherwise any death ends the run. ``agent_params`` adds node parameters
    (e.g. ``neighbor_timeout``) to every agent's parameter file.
    ``agents_per_process`` > 1 runs that many agents per process (``team_node``):
    each is still its own node in its own namespace, at a fraction of the memory.
    By default teams of more than MAX_AGENT_PROCESSES robots are packed so that at
    most that many agent processes run: with loopback-only discovery Fast DDS was
    seen to find no more than 32 participants on a host (a 50-robot team of one
    process each never connected).

    With ``monitor`` (meant for runs without a bag) the monitor node
    (:mod:`wasser_eval.monitor_node`) watches the run from step 0 and leaves its
    summary in ``RunResult.monitor`` for the verdict. The run folder's ``run.json``
    (:mod:`wasser_sim.run_registry`) says where the run's processes are while it lives.
    In real-time mode a window of 100 steps below 95 % of 1/dt is warned about.
    ``viz`` starts the marker node with the recorder (``wasser run`` draws the markers
    into the bag after the run instead, from step 0); ``foxglove_port`` serves the run
    to the Foxglove app there, from the recorder, else the monitor (which receive every
    robot's topics anyway), else from the stand-alone :mod:`wasser_eval.foxglove_node`.

    ``belief_relay`` (lockstep) starts :mod:`wasser_agent.belief_relay_node`, and the
    agents take their teammates' beliefs from its one message a step instead of from
    N - 1 topics.

    ``discovery`` says how the processes find each other: ``'simple'``, Fast DDS's
    loopback discovery (no process more, but it was seen to find at most 32
    participants); ``'server'``, a Fast DDS discovery server of this run on
    127.0.0.1 and a port of the run's domain (:func:`wasser_sim.launch.discovery_port`),
    started before every node and stopped after them; ``'HOST:PORT'``, a server
    someone else runs (several hosts; nothing is kept on the loopback then); ``'auto'``
    (default), a server when the run has more than LOOPBACK_MAX_PROCESSES processes
    or more than MAX_AGENT_PROCESSES robots (:func:`resolve_discovery`).
    The run prints ``team ready in X s`` at step 0 (with ``progress``), counted from
    ``t_command`` (wall time [s since the epoch]; default: the call), and returns it in
    ``RunResult.ready_s``.

    Raises
    ------
    RunError
        When a process dies, the team does not connect, the discovery server does not
        start, or the run overruns ``timeout_s`` (default: generous, the simulator's
        start-up allowance plus 60 s plus 1 s per step, more for teams over 25).
    """
    t_command = time.time() if t_command is None else t_command
    if mode not in ('lockstep', 'realtime'):
        raise ValueError(f"mode must be 'lockstep' or 'realtime', not {mode!r}")
    if agents_per_process is None:
        agents_per_process = -(-scenario.n_robots // MAX_AGENT_PROCESSES)
    n_agent_procs = -(-scenario.n_robots // max(1, int(agents_per_process)))
    # Past the default packing: a longer start allowance, the simulator first, lean
    # agents, and discovery over UDP only.
    many_procs = n_agent_procs > MAX_AGENT_PROCESSES
    # The recorder, else the monitor, serves Foxglove from what it receives anyway; a
    # run with neither gets the stand-alone viewer.
    fox = {} if foxglove_port is None else {'foxglove_port': int(foxglove_port)}
    own_viewer = bool(fox) and not record and not monitor
    if belief_relay and mode != 'lockstep':
        raise ValueError('the belief relay gathers lockstep steps: mode must be lockstep')
    if belief_relay:
        agent_params = {**(agent_params or {}), 'team_beliefs_topic': TEAM_BELIEFS_TOPIC}
    others = 1 + (2 if record and viz else 1 if record else 0) + bool(monitor) + own_viewer \
        + belief_relay
    discovery = resolve_discovery(discovery, n_agent_procs + others, scenario.n_robots)
    # The formation slots from the initial poses the simulator will draw (as the
    # reference runner does), so every process and the bag share them.
    scenario = with_formation_slots(scenario, World(scenario).poses)
    bag_dir, scenario_yaml, params_file = prepare_run_dir(scenario, out_dir, record,
                                                          agent_params)
    monitor_file = _monitor_file(out_dir) if monitor else None

    reservation = DomainReservation(domain_id)
    server = server_xml = clients_xml = None
    if discovery == 'simple':
        env = agent_env = ros_env(reservation.domain_id)
    else:
        local = discovery == 'server'
        server = (f'127.0.0.1:{discovery_port(reservation.domain_id)}' if local
                  else discovery)
        if local:
            # Many agent processes: UDP only (shared memory left some mute at N = 100).
            clients_xml, server_xml = write_discovery_profiles(
                out_dir, discovery_port(reservation.domain_id),
                shared_memory=not many_procs)
        # An outside server may be on another host: discovery leaves the loopback then
        # (the local server's profile keeps every socket on 127.0.0.1).
        base = ros_env(reservation.domain_id, local)
        env = with_discovery_server(base, server, profile=clients_xml)
        agent_env = with_discovery_server(base, server, super_client=False,
                                          profile=clients_xml)
    group = ProcessGroup(env=env, log_dir=os.path.join(out_dir, 'logs'), grace_s=grace_s)
    # The simulator holds every robot at zero while /wasser/estop is true.
    registry = RunRecord(out_dir, group.env, backend='sim', mode=mode,
                         n_robots=scenario.n_robots, steps=scenario.steps,
                         estop_topic='/wasser/estop')
    group.on_start = lambda m: registry.add_process(m.name, m.pid)
    # Many agent processes take long to start on a small machine: the simulator waits
    # for them 2 s more per process beyond the default packing.
    start_timeout = 60.0 + 2.0 * max(0, n_agent_procs - MAX_AGENT_PROCESSES)
    limit = timeout_s if timeout_s is not None else (
        start_timeout + 60.0 + scenario.steps * max(1.0, scenario.n_robots / 25))
    sim_extra = {'start_timeout': start_timeout} if many_procs else {}
    ready = {}

    def on_ready(t_step0: float):
        ready['s'] = t_step0 - t_command
        if progress:
            sys.stderr.write(f'\rrun: team ready in {ready["s"]:.1f} s ({n_agent_procs} agent '
                             f'processes, {len(group.procs)} in all; discovery '
                             f'{"server " + server if server else "simple (loopback)"})\n')
            sys.stderr.flush()
    t0 = time.monotonic()
    state = 'failed'
    try:
        with group:
            if server_xml is not None:
                try:
                    group.discovery_server(server_xml)
                except (OSError, RuntimeError) as exc:
                    raise RunError(str(exc)) from exc
            if record:
                group.python('recorder', 'wasser_eval.recorder_node', '--params-file',
                             _params_file(out_dir, 'recorder', output=bag_dir,
                                          scenario_yaml=scenario_yaml, **fox))
                if viz:
                    # Markers for Foxglove/RViz users who open the bag.
                    group.python('viz', 'wasser_eval.viz_node', '-p',
                                 f'n_robots:={scenario.n_robots}', '-p', 'use_sim_time:=true')
            if own_viewer:
                group.python('foxglove', 'wasser_eval.foxglove_node', '-p',
                             f'port:={int(foxglove_port)}', '-p',
                             f'n_robots:={scenario.n_robots}', '-p', 'use_sim_time:=true')
            # The monitor takes the team's ground truth in one message a step, and its
            # beliefs where one message holds them (the relay's, or the team_node's that
            # holds the whole team), unless it serves Foxglove (its view shows each
            # robot's).
            monitor_fox = {} if record else fox
            team_truth = bool(monitor_file) and not monitor_fox
            whole_team = n_agent_procs == 1 and scenario.n_robots > 1
            team_beliefs = team_truth and (belief_relay or whole_team)
            if monitor_file:
                # The simulator sends a robot's fix with its ground truth: the monitor
                # counts those instead of taking N fix topics more.
                start_monitor(group, out_dir, scenario_yaml, monitor_file, count_fixes=False,
                              **monitor_fox,
                              **({'team_truth_topic': TEAM_TRUTH_TOPIC} if team_truth else {}),
                              **({'team_beliefs_topic': TEAM_BELIEFS_TOPIC} if team_beliefs
                                 else {}))
            # Step 0 waits for the recorder, else for the monitor, on every topic it takes.
            waits_for = 'recorder' if record else ('monitor' if monitor_file else '')
            if waits_for == 'monitor':
                sim_extra['record_topics'] = monitor_topics(bool(fox), fixes=False,
                                                            team_truth=team_truth,
                                                            team_beliefs=team_beliefs)
                sim_extra['record_team_truth'] = team_truth
                sim_extra['record_team_beliefs'] = team_beliefs and belief_relay
            team_extra = ['-p', f'publish_team_beliefs:={TEAM_BELIEFS_TOPIC}'] \
                if team_beliefs and not belief_relay else []
            if belief_relay:
                group.python('belief_relay', 'wasser_agent.belief_relay_node', '-p',
                             f'n_robots:={scenario.n_robots}', '-p', 'use_sim_time:=true')
                sim_extra['belief_relay'] = 'belief_relay'
            k = max(1, int(agents_per_process))
            if k > 1:
                # team_node's agents take each other's beliefs in process (start_agents).
                sim_extra['belief_groups'] = [i // k for i in range(scenario.n_robots)]
            sim_argv = ['--params-file', _params_file(
                out_dir, 'simulator', scenario_yaml=scenario_yaml, mode=mode,
                command_timeout=command_timeout, record_node=waits_for, **sim_extra)]
            # Past the default packing, the agents take long to start on a small machine:
            # the simulator starts (imports, then waits for the team) in the meantime.
            sim_first = many_procs
            if sim_first:
                sim = group.python('simulator', 'wasser_sim.sim_node', *sim_argv,
                                   expected_exit=True)
            agents = start_agents(group, scenario.n_robots, params_file, mode == 'lockstep',
                                  agents_per_process, env=agent_env, announce=True,
                                  lean=sim_first, team_extra=team_extra)
            if not sim_first:
                sim = group.python('simulator', 'wasser_sim.sim_node', *sim_argv,
                                   expected_exit=True)
            log = StepLog(sim.log_path)
            faults = _watch(group, sim, scenario.steps, t0, limit, progress,
                            tolerate_agent_faults, log=log,
                            realtime_dt=scenario.dt if mode == 'realtime' else None,
                            on_ready=on_ready)
            wall = time.monotonic() - t0
            with open(sim.log_path, 'rb') as handle:
                sim_log = handle.read()
            done = _DONE_RE.findall(sim_log)
            stepping = float(done[-1][1]) if done else float('nan')
            # The recorder closes its bag on SIGINT/SIGTERM, the monitor writes its
            # summary; agents log their CPU time and stop.
            group.stop()
            figures = _run_figures(agents.values(), sim_log)
        state = 'finished'
    except KeyboardInterrupt:
        state = 'interrupted'
        if progress:
            sys.stderr.write('\nrun: interrupted; stopping every process\n')
        group.stop()
        raise
    finally:
        registry.close(state)
        reservation.release()
    return RunResult(out_dir, bag_dir if record else None, scenario.steps, wall,
                     reservation.domain_id, stepping, faults, log.step_times, monitor_file,
                     ready.get('s', float('nan')), server or 'simple', n_agent_procs,
                     len(group.procs), **figures)


def _run_figures(agents, sim_log: bytes) -> dict:
    """RunResult's CPU and latency figures from the logs of the stopped agent processes
    (wasser_agent.process_cpu) and the simulator's, ``sim_log`` (wasser_sim.latency)."""
    def read(managed) -> bytes:
        try:
            with open(managed.log_path, 'rb') as handle:
                return handle.read()
        except (OSError, TypeError):
            return b''
    cpu, decisions, processes = read_cpu_lines(read(m) for m in agents)
    median, p95, answers, fixes = read_latency(sim_log)
    return {'agent_cpu_ms': cpu / decisions * 1e3 if decisions else float('nan'),
            'cpu_processes': processes, 'latency_ms': median, 'latency_p95_ms': p95,
            'fixes_answered': answers / fixes if fixes else float('nan')}


def resolve_discovery(discovery: str, n_processes: int, n_robots: int = 0) -> str:
    """``'simple'``, ``'server'`` or an outside server's ``HOST:PORT`` for a run.

    ``'auto'`` takes a server when the run has more than LOOPBACK_MAX_PROCESSES
    processes (simple discovery does not connect them) or more than
    MAX_AGENT_PROCESSES robots (a packed team: N = 100 in 20 processes was ready in
    29 s with a server, 68 s without); smaller runs keep loopback simple discovery,
    which needs no process more and which ``wasser echo`` reads without being told to
    be a super client.
    """
    if discovery == 'auto':
        return ('server' if n_processes > LOOPBACK_MAX_PROCESSES
                or n_robots > MAX_AGENT_PROCESSES else 'simple')
    if discovery in DISCOVERY_MODES:
        return discovery
    host, sep, port = str(discovery).rpartition(':')
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"discovery must be one of {', '.join(DISCOVERY_MODES)} or "
                         f"HOST:PORT, not {discovery!r}")
    return discovery


def _monitor_file(out_dir: str) -> str:
    """Where the monitor writes; an old summary in a re-used folder is removed first."""
    path = os.path.join(out_dir, MONITOR_FILE)
    if os.path.exists(path):
        os.unlink(path)
    return path


def start_monitor(group: ProcessGroup, out_dir: str, scenario_yaml: str, output: str,
                  **params):
    """Start the monitor (:mod:`wasser_eval.monitor_node`) that summarizes a run to
    ``output``; ``params`` are more of its parameters (``foxglove_port``)."""
    return group.python('monitor', 'wasser_eval.monitor_node', '--params-file',
                        _params_file(out_dir, 'monitor', scenario_yaml=scenario_yaml,
                                     output=output, **params))


def prepare_run_dir(scenario: Scenario, out_dir: str, record: bool,
                    agent_params: Optional[dict] = None):
    """Create the run folder with scenario.yaml and agents.yaml; refuse an existing bag.

    Returns ``(bag_dir, scenario_yaml, agents_file)``.
    """
    os.makedirs(out_dir, exist_ok=True)
    bag_dir = os.path.join(out_dir, 'bag')
    if record and os.path.exists(bag_dir) and os.listdir(bag_dir):
        raise RunError(f'{bag_dir} already holds a bag; choose another --out')
    scenario_yaml = yaml.safe_dump(scenario.to_dict(), sort_keys=True)
    with open(os.path.join(out_dir, 'scenario.yaml'), 'w') as handle:
        handle.write(scenario_yaml)
    config = agent_config(scenario)
    agents_file = os.path.join(out_dir, 'agents.yaml')
    with open(agents_file, 'w') as handle:
        handle.write(agent_parameters_yaml(
            {**{f.name: getattr(config, f.name) for f in dataclasses.fields(AgentConfig)},
             **(agent_params or {})}))
    return bag_dir, scenario_yaml, agents_file


def start_agents(group: ProcessGroup, n_robots: int, agents_file: str, lockstep: bool,
                 agents_per_process: int = 1, env: Optional[Dict[str, str]] = None,
                 announce: bool = False, lean: bool = False, team_extra=()) -> dict:
    """Start the agents of robots 0..n-1 (``agents_per_process`` per process); by name.

    ``env`` replaces the group's environment for the agents (a plain discovery client).
    ``announce``: each agent shows itself to the simulator's start check (its status
    publisher) only once its inputs and teammates are matched on its own side too.
    ``lean``: without the parameter and type-description services (14 of an agent's
    ~23 discovery endpoints, which a run never calls), for many agent processes on one
    host, where every endpoint is announced to every other participant.
    ``team_extra``: more arguments of each team_node process (several agents each).
    """
    # In lockstep an agent's clock is its fixes' stamps (AgentNode.now_ns): no /clock,
    # one message a step fewer for every agent.
    common = ['--params-file', agents_file, '-p', f'lockstep:={str(lockstep).lower()}',
              '-p', f'use_sim_time:={str(not lockstep).lower()}']
    if announce:
        common += ['-p', 'announce_when_matched:=true']
    if lean:
        common += ['-p', 'parameter_services:=false',
                   '-p', 'start_type_description_service:=false']
    k = max(1, int(agents_per_process))
    started = {}
    for first in range(0, n_robots, k):
        ids = list(range(first, min(first + k, n_robots)))
        if k == 1:
            name = f'robot_{first}'
            started[name] = group.python(name, 'wasser_agent.agent_node',
                                         '-r', f'__ns:=/robot_{first}',
                                         '-p', f'robot_id:={first}', *common, env=env)
        else:
            name = f'robots_{ids[0]}-{ids[-1]}'
            started[name] = group.python(name, 'wasser_agent.team_node',
                                         '-p', f'robot_ids:={ids}', *common, *team_extra,
                                         env=env)
    return started


def _params_file(out_dir: str, node: str, **params) -> str:
    """Write a ROS 2 parameter file for one node (multi-line text cannot go through -p)."""
    path = os.path.join(out_dir, f'{node}.params.yaml')
    with open(path, 'w') as handle:
        yaml.safe_dump({node: {'ros__parameters': params}}, handle, sort_keys=True)
    return path


def _watch(group: ProcessGroup, sim, steps: int, t0: float, limit: float, progress: bool,
           tolerate_agent_faults: bool = False, log: Optional[StepLog] = None,
           realtime_dt: Optional[float] = None,
           on_ready: Optional[Callable[[float], None]] = None) -> List[str]:
    """Wait for the simulator to finish; raise RunError if anything dies or it overruns.

    ``log`` follows the simulator's (or bridge's) log for the progress bar and the
    step times; with ``realtime_dt`` every window of steps slower than
    REALTIME_FRACTION / realtime_dt is warned about as it is logged; ``on_ready`` is
    told the wall time of step 0 once it is logged.
    Returns the tolerated agent faults, one line each.
    """
    last = -1
    faults: List[str] = []
    log = log if log is not None else StepLog(sim.log_path)
    while True:
        rc = sim.popen.poll()
        dead = group.dead()
        if tolerate_agent_faults:
            for m in [m for m in dead if m.name.startswith('robot')]:
                m.expected_exit = True      # reported once, then no longer watched
                faults.append(f'{m.name} (pid {m.pid}) died with exit {m.popen.returncode} '
                              f'after {time.monotonic() - t0:.1f} s')
                if progress:
                    sys.stderr.write(f'\nrun: FAULT: {faults[-1]}; the run goes on\n')
            dead = [m for m in dead if not m.name.startswith('robot')]
        if dead:
            names = ', '.join(f'{m.name} (pid {m.pid}, exit {m.popen.returncode})' for m in dead)
            detail = '\n'.join(f'--- {m.name} log ---\n{group.log_tail(m)}' for m in dead)
            raise RunError(f'process died during the run: {names}\n{detail}')
        before = len(log.step_times)
        log.poll()
        if on_ready is not None and log.step_times:
            on_ready(log.step_times[0][1])
            on_ready = None
        if realtime_dt:
            _warn_lag(log.step_times, before, realtime_dt)
        if rc is not None:
            if rc != 0:
                raise RunError(f'simulator exited with {rc}\n{group.log_tail(sim)}')
            if progress:
                _progress(steps, steps, t0)
                sys.stderr.write('\n')
            return faults
        if time.monotonic() - t0 > limit:
            raise RunError(f'run overran its {limit:.0f} s limit\n{group.log_tail(sim)}')
        if progress and log.last_step != last:
            last = log.last_step
            _progress(last, steps, t0)
        time.sleep(0.2)


def _warn_lag(step_times, first_new: int, dt: float, stream=sys.stderr):
    """Warn of each new window of steps below REALTIME_FRACTION of 1/dt."""
    target = 1.0 / dt
    for k0, k1, rate in rate_windows(step_times[max(first_new - 1, 0):]):
        if rate < REALTIME_FRACTION * target:
            stream.write(f'\nrun: WARNING: real time lags: steps {k0}-{k1} at {rate:.1f} '
                         f'steps/s, {rate / target:.0%} of 1/dt = {target:.1f}/s\n')
            stream.flush()
