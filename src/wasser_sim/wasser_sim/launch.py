"""Start, watch and stop the processes of a run, by PID, on a private DDS domain.

There is no ``ros2 launch`` here, and Fast DDS has been seen to busy-spin forever in
participant shutdown, so every process is ended the hard way when it must be:
SIGTERM, then SIGKILL after a grace period.  Each run reserves its own
``ROS_DOMAIN_ID`` through a lock file, so runs and tests on one machine never
cross-talk, and discovery is kept on the loopback unless told otherwise.

Large teams find each other through a Fast DDS discovery server
(:func:`start_discovery_server`): loopback simple discovery was seen to find no more
than 32 participants on a host, while a server, one per run on a port of the run's own
domain, connected 100 agent processes.
"""
import fcntl
import glob
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

#: Fast DDS maps a domain id to UDP ports; ids above 232 overflow the port range.
MAX_DOMAIN_ID = 232
#: The robots' topics (relative to their namespaces) a recorder takes; the simulator and
#: the bridge wait for the run's listeners on them before step 0.
RECORD_TOPICS = ('fix', 'detections', 'ground_truth', 'belief', 'safety_status', 'cmd_vel')
#: The simulator's team ground truth: every robot's pose of a step in one
#: geometry_msgs/PoseArray (robot i's is pose i), for a listener that takes them all.
TEAM_TRUTH_TOPIC = '/wasser/ground_truth'
#: std_msgs/Bool, transient local: whether the e-stop holds the robots now, published
#: by the simulator or the bridge (which take /wasser/estop) for the agents.
ESTOP_STATE_TOPIC = '/wasser/estop_state'
_LOCK_DIR = os.path.join(tempfile.gettempdir(), 'wasser-domains')


class DomainReservation:
    """Hold one ROS_DOMAIN_ID for this process's lifetime (an flock'ed file).

    Parameters
    ----------
    domain_id : int, optional
        Take exactly this id (it is not checked against other users); by default
        the first id in [first, MAX_DOMAIN_ID] that no other live reservation holds.
    first : int
        Lowest id to hand out; ids below it are left to the user's own work.
    """

    def __init__(self, domain_id: Optional[int] = None, first: int = 100):
        self._file = None
        if domain_id is not None:
            if not 0 <= domain_id <= MAX_DOMAIN_ID:
                raise ValueError(f'ROS_DOMAIN_ID must be in [0, {MAX_DOMAIN_ID}], '
                                 f'not {domain_id}')
            self.domain_id = domain_id
            return
        os.makedirs(_LOCK_DIR, exist_ok=True)
        # Start at a PID-dependent offset so concurrent reservers rarely contend.
        span = MAX_DOMAIN_ID - first + 1
        start = os.getpid() % span
        for k in range(span):
            candidate = first + (start + k) % span
            handle = open(os.path.join(_LOCK_DIR, f'{candidate}.lock'), 'w')
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                continue
            self._file = handle
            self.domain_id = candidate
            return
        raise RuntimeError('no free ROS_DOMAIN_ID: every id in '
                           f'[{first}, {MAX_DOMAIN_ID}] is held by another run')

    def release(self):
        """Give the id back (also happens when the process exits)."""
        if self._file is not None:
            self._file.close()
            self._file = None


def ros_env(domain_id: int, localhost_only: bool = True,
            base: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """Return an environment for ROS processes on ``domain_id``."""
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    if localhost_only:
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('RCUTILS_LOGGING_BUFFERED_STREAM', '1')
    env['PYTHONUNBUFFERED'] = '1'
    return env


#: Fast DDS's port mapping: PB + DG * domain + offset; offsets 0, 1 (multicast) and
#: 10 + 2 k, 11 + 2 k (participant k's unicast) are taken, 2..9 are free.
_PORT_BASE, _DOMAIN_GAIN, _SERVER_OFFSET = 7400, 250, 2
#: The server's log line once it listens.
SERVER_READY = b'Server is running'


def discovery_port(domain_id: int) -> int:
    """UDP port of a run's discovery server: a free slot of the domain's own port range.

    Every run holds its domain (:class:`DomainReservation`), so its server port is its
    own too, and runs on one machine keep apart with no further bookkeeping.
    """
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f'ROS_DOMAIN_ID must be in [0, {MAX_DOMAIN_ID}], not {domain_id}')
    return _PORT_BASE + _DOMAIN_GAIN * domain_id + _SERVER_OFFSET


#: Fast DDS transports for many participants on one host: every socket on the loopback;
#: shared-memory segments and port queues far above the defaults (512 KiB, 512), which
#: ~100 participants overflow (eProsima/Fast-DDS#6383); a port health check that waits
#: 10 s, not 1 s, so that a starved peer's port is not taken for dead and remade.
_TRANSPORTS_XML = """    <transport_descriptors>
      <transport_descriptor>
        <transport_id>wasser_shm</transport_id>
        <type>SHM</type>
        <segment_size>4194304</segment_size>
        <port_queue_capacity>2048</port_queue_capacity>
        <healthy_check_timeout_ms>10000</healthy_check_timeout_ms>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>wasser_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
"""
_PARTICIPANT_XML = """    <participant profile_name="{name}" is_default_profile="true">
      <rtps>
{extra}        <userTransports>
{transports}        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
{builtin}          <mutation_tries>{tries}</mutation_tries>
        </builtin>
      </rtps>
    </participant>
"""
#: Ports a participant tries before it gives up listening: each process's participant
#: starts at the domain's first slot and moves on while a port is taken, and Fast DDS's
#: default of 100 leaves the 101st participant of a domain on a host deaf.
MUTATION_TRIES = 1000
#: The GUID prefix of server 0 that ROS_DISCOVERY_SERVER's first entry names.
SERVER_PREFIX = '44.53.00.5f.45.50.52.4f.53.49.4d.41'


def write_discovery_profiles(folder: str, port: int,
                             shared_memory: bool = True) -> Tuple[str, str]:
    """Write the Fast DDS XML profiles of a loopback discovery server and its clients.

    The clients' profile (``FASTRTPS_DEFAULT_PROFILES_FILE``) only sets the transports;
    ROS_DISCOVERY_SERVER makes them clients. The server's profile makes it server 0 on
    ``127.0.0.1:port`` with the same transports (``fast-discovery-server -x``: the
    file's settings are the server's). ``shared_memory`` false leaves UDP on the
    loopback only: with ~100 participants on one host, shared memory now and then left
    one participant mute (what it sent never arrived: 4 runs of 5), UDP did not (docs/
    performance.md, "Discovery at scale"). Returns ``(clients_xml, server_xml)``.
    """
    os.makedirs(folder, exist_ok=True)
    head = ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
            '  <profiles>\n')
    tail = '  </profiles>\n</dds>\n'
    transports = ''.join(f'          <transport_id>{t}</transport_id>\n' for t in (
        ('wasser_shm', 'wasser_udp') if shared_memory else ('wasser_udp',)))
    clients = head + _TRANSPORTS_XML + _PARTICIPANT_XML.format(
        name='wasser_client', extra='', builtin='', tries=MUTATION_TRIES,
        transports=transports) + tail
    server = head + _TRANSPORTS_XML + _PARTICIPANT_XML.format(
        name='wasser_server', extra=f'        <prefix>{SERVER_PREFIX}</prefix>\n',
        tries=MUTATION_TRIES, transports=transports,
        builtin=('          <discovery_config>\n'
                 '            <discoveryProtocol>SERVER</discoveryProtocol>\n'
                 '          </discovery_config>\n'
                 '          <metatrafficUnicastLocatorList>\n'
                 '            <locator><udpv4><address>127.0.0.1</address>'
                 f'<port>{int(port)}</port></udpv4></locator>\n'
                 '          </metatrafficUnicastLocatorList>\n')) + tail
    paths = (os.path.join(folder, 'fastdds-clients.xml'),
             os.path.join(folder, 'fastdds-server.xml'))
    for path, text in zip(paths, (clients, server)):
        with open(path, 'w') as handle:
            handle.write(text)
    return paths


def with_discovery_server(env: Dict[str, str], address: str,
                          super_client: bool = True,
                          profile: Optional[str] = None) -> Dict[str, str]:
    """``env`` made a client of the discovery server(s) at ``address`` (``HOST:PORT``).

    A plain client learns only the endpoints that match its own, which is all an agent
    needs; a node that reads the ROS graph (the simulator's and recorder's checks that
    every agent is on every topic, ``wasser echo``) must be a *super client*, which
    learns everything: ``ROS_SUPER_CLIENT=TRUE``, which Fast DDS 2.14 reads itself.
    ``profile``: the clients' XML profile (:func:`write_discovery_profiles`); with it
    the discovery range is SUBNET, so that rmw_fastrtps's LOCALHOST settings cannot
    stand in for the profile's transports (not checked: whether they would); the
    profile itself keeps every socket on 127.0.0.1 (checked with ``ss``).
    """
    env = dict(env)
    if profile is not None:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = profile
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    env['ROS_DISCOVERY_SERVER'] = address
    if super_client:
        env['ROS_SUPER_CLIENT'] = 'TRUE'
    else:
        env.pop('ROS_SUPER_CLIENT', None)
    return env


def discovery_server_argv(server_xml: str):
    """The command and environment that start a Fast DDS discovery server from its profile.

    The server is the ``fast-discovery-server`` of the Fast DDS wheel next to this
    interpreter; its shared libraries lie in the wheels' folders, which the binary does
    not search by itself. Returns ``(argv, env)``.

    Raises
    ------
    FileNotFoundError
        When the interpreter's prefix has no ``fast-discovery-server``.
    """
    prefix = sys.prefix
    binary = os.path.join(prefix, 'bin', 'fast-discovery-server')
    if not os.path.exists(binary):
        raise FileNotFoundError(f'no Fast DDS discovery server at {binary}; run scripts/setup')
    libs = [os.path.join(prefix, 'lib')] + sorted(glob.glob(os.path.join(
        prefix, 'lib', 'python3*', 'site-packages', 'ros_fastrtps.libs')))
    env = {k: v for k, v in os.environ.items() if k not in (
        'ROS_DISCOVERY_SERVER', 'ROS_SUPER_CLIENT', 'FASTRTPS_DEFAULT_PROFILES_FILE')}
    env['LD_LIBRARY_PATH'] = os.pathsep.join(
        libs + [p for p in env.get('LD_LIBRARY_PATH', '').split(os.pathsep) if p])
    return [binary, '-x', server_xml], env


def process_start_time(pid: Optional[int] = None) -> float:
    """Wall time [s since the epoch] at which process ``pid`` (default: this one) began.

    From ``/proc``: the process's start in clock ticks after boot against the uptime,
    to 10 ms; where ``/proc`` is not readable, now.
    """
    try:
        with open(f'/proc/{pid or os.getpid()}/stat', 'rb') as handle:
            # The command name may hold spaces: the fields after its ')' are plain.
            fields = handle.read().rsplit(b')', 1)[1].split()
        with open('/proc/uptime', 'rb') as handle:
            uptime = float(handle.read().split()[0])
        age = uptime - int(fields[19]) / os.sysconf('SC_CLK_TCK')
        return time.time() - max(age, 0.0)
    except (OSError, IndexError, ValueError):
        return time.time()


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux).

    ``prctl(PR_SET_PDEATHSIG)``: a run whose orchestrator is SIGKILLed (or dies any
    other way) must not leave its agents, simulator, bridge or recorder running
    with parent 1; on SIGTERM the bridge commands zero velocity and the recorder
    closes its bag.  A no-op where prctl is not available.
    """
    try:
        import ctypes
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, int(sig))
    except (OSError, AttributeError):
        pass


def raise_on_termination() -> None:
    """Turn SIGTERM and SIGHUP into KeyboardInterrupt in this (orchestrating) process.

    ``timeout``, systemd, CI and a closed terminal stop a program with SIGTERM or
    SIGHUP; with this the run stops every process of the run, in order, exactly as
    on Ctrl-C, instead of dying and leaving them running.
    """
    def interrupt(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, interrupt)


#: Run by the reaper: wait for the orchestrator to go, then end what it left behind.
_REAPER = r"""
import os, signal, sys, time
parent, pid_file, grace = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
while os.getppid() == parent:
    time.sleep(0.2)
try:
    pids = [int(p) for p in open(pid_file).read().split()]
except OSError:
    pids = []
def alive(p):
    try:
        os.kill(p, 0)
        return True
    except OSError:
        return False
for sig in (signal.SIGTERM, signal.SIGKILL):
    for p in pids:
        if alive(p):
            try:
                os.kill(p, sig)
            except OSError:
                pass
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.1)
try:
    os.unlink(pid_file)
except OSError:
    pass
"""


@dataclass
class Managed:
    """One started process and what it is for."""

    name: str
    popen: subprocess.Popen
    log_path: Optional[str] = None
    expected_exit: bool = False

    @property
    def pid(self) -> int:
        return self.popen.pid


@dataclass
class ProcessGroup:
    """Processes started for one run; ``stop()`` ends every one of them by PID.

    Use as a context manager so that the processes are ended also when the caller
    fails.  Each process runs in its own session (process group), so a Ctrl-C in
    the terminal reaches only the orchestrator, which then stops them in order;
    each also gets SIGTERM from the kernel if the orchestrator itself dies
    (:func:`die_with_parent`). ``on_start`` is told of every process started (the
    run's ``run.json``, :mod:`wasser_sim.run_registry`).
    """

    env: Dict[str, str]
    log_dir: Optional[str] = None
    grace_s: float = 5.0
    procs: List[Managed] = field(default_factory=list)
    on_start: Optional[Callable[[Managed], None]] = None
    _reaper: Optional[subprocess.Popen] = None
    _pid_file: Optional[str] = None

    def _watch_parent(self, pid: int) -> None:
        """Record ``pid`` for the reaper, started with the first process.

        The children get SIGTERM when this process dies (:func:`die_with_parent`),
        but Fast DDS has been seen to spin for good in shutdown: the reaper, a small
        process of its own session that outlives this one, SIGKILLs whatever is
        still up ``grace_s`` after the orchestrator is gone.
        """
        if self._reaper is None:
            fd, self._pid_file = tempfile.mkstemp(prefix='wasser-run-', suffix='.pids')
            os.close(fd)
            self._reaper = subprocess.Popen(
                [sys.executable, '-c', _REAPER, str(os.getpid()), self._pid_file,
                 str(self.grace_s)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, start_new_session=True)
        with open(self._pid_file, 'a') as handle:
            handle.write(f'{pid}\n')

    def start(self, name: str, argv: List[str], expected_exit: bool = False,
              env: Optional[Dict[str, str]] = None) -> Managed:
        """Start ``argv`` as ``name``, its output to ``log_dir/name.log`` when set.

        ``env`` replaces the group's environment for this process.
        """
        log_path = None
        if self.log_dir is not None:
            os.makedirs(self.log_dir, exist_ok=True)
            log_path = os.path.join(self.log_dir, f'{name}.log')
            out = open(log_path, 'wb')
        else:
            out = subprocess.DEVNULL
        try:
            popen = subprocess.Popen(argv, env=self.env if env is None else env, stdout=out,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, preexec_fn=die_with_parent)
        finally:
            if out is not subprocess.DEVNULL:
                out.close()
        managed = Managed(name, popen, log_path, expected_exit)
        self.procs.append(managed)
        self._watch_parent(popen.pid)
        if self.on_start is not None:
            self.on_start(managed)
        return managed

    def python(self, name: str, module: str, *ros_args: str, **kw) -> Managed:
        """Start ``python -m module --ros-args ros_args...`` with this interpreter."""
        argv = [sys.executable, '-m', module]
        if ros_args:
            argv += ['--ros-args', *ros_args]
        return self.start(name, argv, **kw)

    def discovery_server(self, server_xml: str, timeout_s: float = 10.0) -> Managed:
        """Start a Fast DDS discovery server from its profile; return once it listens.

        Started before the nodes, it is stopped after them (``stop()`` goes in reverse
        start order), by PID like every process of the group, reaper included.

        Raises
        ------
        RuntimeError
            When the server exits (a port in use) or does not listen within
            ``timeout_s``; the message holds its log.
        """
        argv, env = discovery_server_argv(server_xml)
        managed = self.start('discovery', argv, env=env)
        deadline = time.monotonic() + timeout_s
        while True:
            log = b''
            if managed.log_path and os.path.exists(managed.log_path):
                with open(managed.log_path, 'rb') as handle:
                    log = handle.read()
            unlogged = managed.log_path is None and time.monotonic() > deadline - timeout_s + 0.5
            if (SERVER_READY in log or unlogged) and managed.popen.poll() is None:
                return managed   # without a log: alive after 0.5 s
            if managed.popen.poll() is not None or time.monotonic() > deadline:
                why = (f'exited with {managed.popen.returncode}'
                       if managed.popen.poll() is not None
                       else f'did not listen within {timeout_s:g} s')
                self.stop(managed)
                raise RuntimeError(f'discovery server ({server_xml}) {why}\n'
                                   f'{self.log_tail(managed)}')
            time.sleep(0.05)

    def dead(self) -> List[Managed]:
        """Processes that exited although they were meant to keep running."""
        return [m for m in self.procs if not m.expected_exit and m.popen.poll() is not None]

    def log_tail(self, managed: Managed, lines: int = 20) -> str:
        """Last lines of a process's log, for error messages."""
        if not managed.log_path or not os.path.exists(managed.log_path):
            return ''
        with open(managed.log_path, 'rb') as handle:
            text = handle.read().decode(errors='replace')
        return '\n'.join(text.splitlines()[-lines:])

    def stop(self, managed: Optional[Managed] = None, sig: int = signal.SIGTERM):
        """End one process, or all in reverse start order: ``sig``, then SIGKILL."""
        targets = [managed] if managed is not None else list(reversed(self.procs))
        for m in targets:
            if m.popen.poll() is None:
                try:
                    os.kill(m.pid, sig)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + self.grace_s
        for m in targets:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                m.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(m.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                m.popen.wait()
        if managed is None and self._reaper is not None:
            # Everything is down: the reaper has nothing left to do.
            self._reaper.kill()
            self._reaper.wait()
            self._reaper = None
            try:
                os.unlink(self._pid_file)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False


def agent_parameters_yaml(config_values: dict) -> str:
    """A ROS 2 parameter file giving every agent (any namespace) the same settings."""
    import yaml

    params = {}
    for key, value in config_values.items():
        if key in ('obstacles', 'formation_slots', 'formation_centre') and not len(value):
            continue    # an empty list has no type in a ROS parameter file
        if key == 'obstacles':
            value = [float(v) for row in value for v in row]
        elif key == 'formation_slots':
            value = [int(v) for v in value]
        elif isinstance(value, tuple):
            value = [float(v) for v in value]
        params[key] = value
    return yaml.safe_dump({'/**': {'ros__parameters': params}}, sort_keys=True)


def monitor_topics(foxglove: bool, fixes: bool = True, team_truth: bool = False,
                   team_beliefs: bool = False) -> List[str]:
    """The robots' topics the monitor takes (``wasser_eval.monitor_node.watched_topics``,
    not imported here: it needs rclpy): ``fix`` only when it counts fixes,
    ``ground_truth`` unless it takes the team's (``TEAM_TRUTH_TOPIC``), ``belief``
    unless it takes a TeamBeliefs topic."""
    return (['fix'] if fixes else []) + ([] if team_truth else ['ground_truth']) + (
        [] if team_beliefs else ['belief']) + ['safety_status'] + (
        ['detections'] if foxglove else [])
