"""A fake fleet of TurtleBot-style robots for the bridge tests (a script, not collected).

Not the simulator: it shares no code with ``wasser_sim.world``.  Each robot
``i`` is a unicycle integrated in real time from the latest command on its own
command topic, held until the next one arrives (a base without a command
timeout of its own, so only the bridge's watchdog can stop it).  Topics, per
robot, under ``/<prefix><i>`` (``/tb3_0`` ...):

- ``cmd_vel``: in, geometry_msgs/Twist, or TwistStamped where ``command_types``
  says ``twist_stamped``;
- ``odom``: out, nav_msgs/Odometry, or ``amcl_pose``
  (PoseWithCovarianceStamped) where ``localization_types`` says
  ``pose_with_covariance``: the true pose plus Gaussian noise of a fixed
  per-robot covariance, which the message reports, at ``rate``;
- ``ground_truth``: out, nav_msgs/Odometry, the true pose (for scoring);
- ``detections``: out, wasser_msgs/Detections, for the robots listed in
  ``detections_for``: an on-board range sensor on the true positions within
  ``sensing_range``, ids in *descending* order (the bridge must sort them).

With ``estop_file`` set it is also the operator's e-stop button: it publishes
``std_msgs/Bool`` on ``/wasser/estop`` once each time the file's content
changes to ``true`` or ``false`` (reliable, volatile), so a stop holds only
because the bridge latches it.
"""
import math
import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from std_msgs.msg import Bool

from wasser_msgs.msg import Detections


class FakeFleet(Node):
    """Unicycles driven by their command topics, reporting noisy odometry."""

    def __init__(self):
        super().__init__('fake_fleet')
        p = self.declare_parameter
        poses = p('initial_poses', Parameter.Type.DOUBLE_ARRAY, ParameterDescriptor(
            description='x, y, theta per robot [m, m, rad]', read_only=True)).value
        self.prefix = p('prefix', 'tb3_', ParameterDescriptor(
            description='robot namespace prefix', read_only=True)).value
        self.noise = p('noise', 0.02, ParameterDescriptor(
            description='largest position noise std [m]', read_only=True)).value
        self.heading_noise = p('heading_noise', 0.01, ParameterDescriptor(
            description='heading noise std [rad]', read_only=True)).value
        self.slip = p('slip', 0.02, ParameterDescriptor(
            description='relative std of the executed speed [1]', read_only=True)).value
        rate = p('rate', 50.0, ParameterDescriptor(
            description='integration and odometry rate [Hz]', read_only=True)).value
        self.frame = p('frame', 'world', ParameterDescriptor(
            description='frame of the poses', read_only=True)).value
        seed = p('seed', 0, ParameterDescriptor(description='noise seed', read_only=True)).value
        self.estop_file = p('estop_file', '', ParameterDescriptor(
            description='file holding true/false: publish it on /wasser/estop when it changes',
            read_only=True)).value
        if not poses or len(poses) % 3:
            raise ValueError('parameter initial_poses: give x, y, theta per robot')
        self.poses = np.asarray(poses, float).reshape(-1, 3)
        n = len(self.poses)
        loc_types = p('localization_types', ['odometry'] * n, ParameterDescriptor(
            description='odometry or pose_with_covariance, per robot', read_only=True)).value
        cmd_types = p('command_types', ['twist'] * n, ParameterDescriptor(
            description='twist or twist_stamped, per robot', read_only=True)).value
        detect = p('detections_for', [-1], ParameterDescriptor(
            description='robots with an on-board range sensor ([-1]: none)',
            read_only=True)).value
        self.detections_for_s = p('detections_for_s', float('inf'), ParameterDescriptor(
            description='the on-board range sensors fall silent this long after the first '
                        'moving command [s]',
            read_only=True)).value
        self.sensing_range = p('sensing_range', 1.2, ParameterDescriptor(
            description='reach of the on-board range sensors [m]', read_only=True)).value
        every = p('localization_every', [1] * n, ParameterDescriptor(
            description='per robot: publish its localization every this many ticks (a source '
                        'slower than the bridge, such as AMCL)', read_only=True)).value
        self.det_every = p('detections_every', 1, ParameterDescriptor(
            description='the on-board range sensors publish every this many ticks',
            read_only=True)).value
        latched = p('latched', [-1], ParameterDescriptor(
            description="robots localized as by AMCL: a latched (transient local) publisher "
                        'that publishes at the start, then only after moving 5 cm or turning '
                        '0.2 rad ([-1]: none)', read_only=True)).value
        until = p('localization_for_s', [math.inf] * n, ParameterDescriptor(
            description='per robot: its localization stops this long after the first moving '
                        'command [s]', read_only=True)).value
        if len(loc_types) != n or len(cmd_types) != n or len(every) != n or min(every) < 1 \
                or len(until) != n:
            raise ValueError('localization_types, command_types, localization_every and '
                             'localization_for_s need one entry per robot (every >= 1)')
        self.every, self.until, self.ticks = list(every), list(until), 0
        self.rng = np.random.default_rng(seed)
        # A fixed, anisotropic noise covariance per robot (what its "localization" reports).
        self.cov = []
        for _ in range(n):
            s = self.noise * self.rng.uniform(0.5, 1.0, 2)
            a = self.rng.uniform(0, np.pi)
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            self.cov.append(rot @ np.diag(s ** 2) @ rot.T)
        self.cmd = [(0.0, 0.0)] * n
        self.received = [0] * n
        qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
        kept = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                          durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self.latched = {i: None for i in latched if 0 <= i < n}   # -> pose last published
        self.pub_loc, self.pub_truth, self.loc_types = [], [], loc_types
        for i in range(n):
            ns = f'/{self.prefix}{i}'
            if loc_types[i] == 'odometry':
                self.pub_loc.append(self.create_publisher(Odometry, f'{ns}/odom', qos))
            elif loc_types[i] == 'pose_with_covariance':
                self.pub_loc.append(self.create_publisher(
                    PoseWithCovarianceStamped, f'{ns}/amcl_pose',
                    kept if i in self.latched else qos))
            else:
                raise ValueError(f'localization_types[{i}]: {loc_types[i]!r}')
            self.pub_truth.append(self.create_publisher(Odometry, f'{ns}/ground_truth', qos))
            if cmd_types[i] == 'twist':
                self.create_subscription(Twist, f'{ns}/cmd_vel',
                                         lambda m, i=i: self._on_cmd(i, m), qos)
            elif cmd_types[i] == 'twist_stamped':
                self.create_subscription(TwistStamped, f'{ns}/cmd_vel',
                                         lambda m, i=i: self._on_cmd(i, m.twist), qos)
            else:
                raise ValueError(f'command_types[{i}]: {cmd_types[i]!r}')
        self.pub_det = {i: self.create_publisher(Detections, f'/{self.prefix}{i}/detections',
                                                 qos) for i in detect if 0 <= i < n}
        self.pub_estop = self.create_publisher(Bool, '/wasser/estop', qos)
        self._estop_state = None
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.t_last = time.monotonic()
        self.t_moving = None      # when the first moving command came
        self.create_timer(1.0 / rate, self._tick, clock=steady)
        if self.estop_file:
            self.create_timer(0.05, self._poll_estop, clock=steady)
        self.get_logger().info(f'{n} robots under /{self.prefix}<i>')

    def _on_cmd(self, i: int, twist: Twist):
        self.cmd[i] = (float(twist.linear.x), float(twist.angular.z))
        if self.t_moving is None and self.cmd[i] != (0.0, 0.0):
            self.t_moving = time.monotonic()
        self.received[i] += 1

    def _tick(self):
        now = time.monotonic()
        dt = min(now - self.t_last, 0.1)
        self.t_last = now
        stamp = self.get_clock().now().to_msg()
        self.ticks += 1
        for i, (v, w) in enumerate(self.cmd):
            v *= 1.0 + self.slip * self.rng.standard_normal()
            x, y, th = self.poses[i]
            mid = th + 0.5 * w * dt
            self.poses[i] = (x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt,
                             math.atan2(math.sin(th + w * dt), math.cos(th + w * dt)))
            self._publish(i, stamp)
        sensing = (self.t_moving is None or now - self.t_moving < self.detections_for_s) \
            and self.ticks % self.det_every == 0
        for i, pub in (self.pub_det.items() if sensing else ()):
            d = np.linalg.norm(self.poses[:, :2] - self.poses[i, :2], axis=1)
            ids = [j for j in range(len(d) - 1, -1, -1) if j != i and d[j] <= self.sensing_range]
            det = Detections()
            det.header.stamp, det.header.frame_id = stamp, self.frame
            det.robot_id, det.sensing_range = i, float(self.sensing_range)
            det.ids = ids
            det.ranges = [float(d[j]) for j in ids]
            pub.publish(det)

    def _publish(self, i: int, stamp):
        x, y, th = self.poses[i]
        truth = Odometry()
        truth.header.stamp, truth.header.frame_id = stamp, self.frame
        truth.child_frame_id = f'{self.prefix}{i}/base_footprint'
        truth.pose.pose.position.x, truth.pose.pose.position.y = float(x), float(y)
        truth.pose.pose.orientation.z = math.sin(th / 2)
        truth.pose.pose.orientation.w = math.cos(th / 2)
        truth.twist.twist.linear.x, truth.twist.twist.angular.z = self.cmd[i]
        self.pub_truth[i].publish(truth)
        zx, zy = self.rng.multivariate_normal([x, y], self.cov[i])
        zth = th + self.heading_noise * self.rng.standard_normal()
        msg = Odometry() if self.loc_types[i] == 'odometry' else PoseWithCovarianceStamped()
        msg.header.stamp, msg.header.frame_id = stamp, self.frame
        if isinstance(msg, Odometry):
            msg.child_frame_id = truth.child_frame_id
            msg.twist.twist = truth.twist.twist
        pose = msg.pose.pose
        pose.position.x, pose.position.y = float(zx), float(zy)
        pose.orientation.z, pose.orientation.w = math.sin(zth / 2), math.cos(zth / 2)
        cov = [0.0] * 36
        cov[0], cov[1], cov[6], cov[7] = (float(c) for c in self.cov[i].reshape(4))
        cov[14] = cov[21] = cov[28] = 1e3
        cov[35] = self.heading_noise ** 2
        msg.pose.covariance = cov
        stopped = self.t_moving is not None and \
            time.monotonic() - self.t_moving >= self.until[i]
        if i in self.latched:
            last = self.latched[i]
            if last is not None and math.hypot(x - last[0], y - last[1]) < 0.05 \
                    and abs(math.remainder(th - last[2], math.tau)) < 0.2:
                return
            self.latched[i] = (x, y, th)
        if self.ticks % self.every[i] == 0 and not stopped:
            self.pub_loc[i].publish(msg)

    def _poll_estop(self):
        try:
            with open(self.estop_file) as handle:
                text = handle.read().strip().lower()
        except OSError:
            return
        if text in ('true', 'false') and text != self._estop_state:
            self._estop_state = text
            self.pub_estop.publish(Bool(data=text == 'true'))
            self.get_logger().info(f'e-stop {text}')


def main(args=None):
    """Drive the fleet until stopped."""
    rclpy.init(args=args)
    node = None
    try:
        node = FakeFleet()
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(0)


if __name__ == '__main__':
    main()
