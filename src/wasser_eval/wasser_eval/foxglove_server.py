"""Serve the team to the Foxglove app over its WebSocket protocol, with the Foxglove SDK.

No rclpy: :class:`TeamServer` takes a :class:`wasser_eval.foxglove_scene.TeamState` and
a step's simulation time, and logs the scene, the frame transforms, the time series and
the safety table (:mod:`wasser_eval.foxglove_scene`) on JSON channels of a
``foxglove.start_server`` WebSocket server (subprotocol ``foxglove.sdk.v1``).  The
server advertises the ``Time`` capability and broadcasts each step's simulation time,
so the app's clock is the run's.  A step is only drawn when some client subscribes to a
channel, so an unwatched server costs next to nothing, and at most ``max_rate`` steps
per second of wall time are drawn (a lockstep run goes faster than any eye; the time
is broadcast for every step), so that watching does not slow the run it shows.
"""
import time
from typing import Optional

import foxglove
from foxglove.websocket import Capability

from wasser_eval.foxglove_scene import (SCHEMAS, TOPIC_SAFETY, TOPIC_SCENE, TOPIC_TEAM,
                                        TOPIC_TRANSFORMS, TeamState, frame_transforms,
                                        scene_update, team_safety, team_series)
from wasser_eval.markers import MarkerSettings

#: Default port of ``--foxglove`` (Foxglove's own default).
DEFAULT_PORT = 8765
#: Default most steps drawn per second of wall time [Hz].
DEFAULT_MAX_RATE = 20.0


class TeamServer:
    """A Foxglove WebSocket server with the team's four channels.

    Parameters
    ----------
    port : int
        TCP port; 0 picks a free one (see :attr:`port`).
    host : str
        Address to listen on: ``127.0.0.1`` (this machine only) or ``0.0.0.0`` (any).
    name : str
        Server name the app shows.
    max_rate : float
        Most steps drawn per second of wall time [Hz]; 0: every step.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = '127.0.0.1',
                 name: str = 'wasser', max_rate: float = DEFAULT_MAX_RATE):
        self.min_period = 1.0 / max_rate if max_rate > 0 else 0.0
        self._last_drawn = -float('inf')
        self._context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port,
                                            capabilities=[Capability.Time],
                                            context=self._context)
        self.channels = {topic: foxglove.Channel(topic, schema=schema, context=self._context)
                         for topic, schema in SCHEMAS.items()}
        self.published = 0

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.server.port

    def watched(self) -> bool:
        """Whether any client subscribes to a channel."""
        return any(channel.has_sinks() for channel in self.channels.values())

    def publish(self, settings: MarkerSettings, state: TeamState, t_ns: int,
                frame: str = 'map', sensing_range: Optional[float] = None) -> bool:
        """Broadcast ``t_ns`` as the time and log the step; False when it is not drawn
        (nobody watches, or the last step was drawn less than ``1 / max_rate`` ago)."""
        if not self.due(t_ns):
            return False
        self.draw(settings, state, t_ns, frame, sensing_range)
        return True

    def due(self, t_ns: int) -> bool:
        """Broadcast ``t_ns`` as the time; whether that step is to be drawn (someone
        watches, and the last step was drawn at least ``1 / max_rate`` ago).

        A caller that builds the state only for drawn steps asks this first, then
        :meth:`draw`.
        """
        self.server.broadcast_time(int(t_ns))
        return (time.monotonic() - self._last_drawn >= self.min_period
                and self.watched())

    def draw(self, settings: MarkerSettings, state: TeamState, t_ns: int,
             frame: str = 'map', sensing_range: Optional[float] = None):
        """Log the step on every channel that a client subscribes to."""
        self._last_drawn = time.monotonic()
        payloads = {
            TOPIC_SCENE: lambda: scene_update(settings, state, t_ns, frame),
            TOPIC_TRANSFORMS: lambda: frame_transforms(state, t_ns, frame),
            TOPIC_TEAM: lambda: team_series(state, t_ns, sensing_range or 1.2),
            TOPIC_SAFETY: lambda: team_safety(state, t_ns),
        }
        for topic, make in payloads.items():
            channel = self.channels[topic]
            if channel.has_sinks():
                channel.log(make(), log_time=int(t_ns))
        self.published += 1

    def close(self):
        """Stop the server (clients see it close)."""
        self.server.stop()
