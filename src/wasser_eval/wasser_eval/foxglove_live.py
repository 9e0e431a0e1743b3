"""A live run shown in Foxglove, from the messages its listener receives anyway.

:class:`LiveView` is handed each robot message as it arrives (ground truth, belief,
detections, safety status) and draws the team on a
:class:`wasser_eval.foxglove_server.TeamServer` each time every robot's ground truth
of a step is in (:class:`wasser_eval.foxglove_scene.StepGate`), at most ``max_rate``
steps a second.  The run's listener hosts it: the recorder (a recorded run) or the
monitor (``--no-record``), which subscribe to those topics already, so watching a run
adds no DDS reader and no delivery to the team's publishers (docs/performance.md,
"Foxglove server"); the stand-alone :mod:`wasser_eval.foxglove_node` hosts it when
the run has neither.

Payloads are kept as they come and decoded only for the steps drawn: with
``decoders`` (a listener that subscribes raw) each kind has its decoder of the
serialized bytes, :data:`wasser_eval.foxglove_node.RAW_DECODERS`; without, payloads
are the messages themselves (an rclpy callback's, or rosbags').
"""
import re
from typing import Callable, Dict, Optional

from wasser_eval import foxglove_scene as fs
from wasser_eval.foxglove_server import TeamServer
from wasser_eval.markers import MarkerSettings

#: A robot topic's namespace and last name, e.g. ``/robot_3/belief``.
ROBOT_TOPIC = re.compile(r'^/robot_(\d+)/(ground_truth|belief|detections|safety_status)$')
_LATEST = ('belief', 'detections', 'safety_status')
_ON = {'belief': fs.on_belief, 'detections': fs.on_detections}


def _identity(msg):
    return msg


def serving_banner(what: str, host: str, port: int) -> str:
    """``serving WHAT to Foxglove on ws://HOST:PORT ...``: the line a server's host logs
    once it listens (``wasser run`` and the tests read the port from it)."""
    return f'serving {what} to Foxglove on ws://{host}:{port} (subprotocol foxglove.sdk.v1)'


class LiveView:
    """Draw a live team on ``server`` from the messages fed to it (module docstring).

    Parameters
    ----------
    server : TeamServer
        Where the steps are drawn.
    n_robots : int
        Robots of the team: a step is drawn once all their ground truths are in.
    decoders : dict, optional
        ``'stamp'`` (payload -> header stamp [ns]), ``'recovery'`` (payload -> bool) and
        one decoder per topic kind (payload -> message-like object), for serialized
        payloads; None: payloads are messages.
    """

    def __init__(self, server: TeamServer, n_robots: int,
                 decoders: Optional[Dict[str, Callable]] = None):
        self.server = server
        self.n = int(n_robots)
        self.settings, self.frame, self.sensing_range = MarkerSettings(), 'map', 1.2
        self.state = fs.TeamState()
        self.gate = fs.StepGate(self.n)
        decoders = decoders or {}
        self._stamp = decoders.get('stamp', fs.stamp_of)
        self._recovery = decoders.get('recovery', lambda msg: msg.recovery)
        self._decode = {kind: decoders.get(kind, _identity)
                        for kind in ('ground_truth',) + _LATEST}
        self._latest = {kind: {} for kind in _LATEST}
        #: Called before a step is drawn (a listener that takes its inputs lazily).
        self.before_draw: Optional[Callable[[], None]] = None

    def configure(self, scenario: dict):
        """Take the arena, obstacles, target, frame and sensing range from a scenario."""
        self.settings = MarkerSettings.from_scenario(scenario)
        self.frame = str(scenario.get('frame', 'map'))
        self.sensing_range = float(scenario.get('sensing_range', self.sensing_range))

    def banner(self, host: str) -> str:
        """The line a host logs once the server listens (scripts read the port from it)."""
        return serving_banner(f'{self.n} robots', host, self.server.port)

    # -- inputs ---------------------------------------------------------------------------

    def truth(self, i: int, payload):
        """Robot ``i``'s ground truth; draws the step when it completes one that is due."""
        t_ns = self._stamp(payload)
        if self.gate.truth(i, t_ns, payload) and self.server.due(t_ns):
            self._draw(t_ns)

    def put(self, i: int, kind: str, payload):
        """Robot ``i``'s message of ``kind`` (a robot topic's last name): a ground truth
        may draw its step; every safety status counts its recovery; of the others and
        of the statuses, the latest is shown."""
        if kind == 'ground_truth':
            self.truth(i, payload)
            return
        if kind == 'safety_status':
            self.state.recoveries_total += bool(self._recovery(payload))
        self._latest[kind][i] = payload

    def feed(self, topic: str, payload):
        """A message of ``topic``; topics other than a robot's four are ignored."""
        found = ROBOT_TOPIC.match(topic)
        if found is not None and int(found.group(1)) < self.n:
            self.put(int(found.group(1)), found.group(2), payload)

    # -- drawing --------------------------------------------------------------------------

    def _draw(self, t_ns: int):
        if self.before_draw is not None:
            self.before_draw()
        state, decode = self.state, self._decode
        for i, payload in self.gate.payloads.items():
            fs.on_truth(state, i, decode['ground_truth'](payload))
        for payload in self._latest['safety_status'].values():
            fs.on_safety(state, decode['safety_status'](payload), count=False)
        for kind, on in _ON.items():
            for payload in self._latest[kind].values():
                on(state, decode[kind](payload))
        for latest in self._latest.values():
            latest.clear()
        self.server.draw(self.settings, state, t_ns, self.frame, self.sensing_range)

    def close(self) -> int:
        """Stop the server; the number of steps drawn."""
        self.server.close()
        return self.server.published
