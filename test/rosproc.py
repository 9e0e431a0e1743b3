"""Shared helpers for tests that start real ROS processes."""
import contextlib
import os

from wasser_sim.launch import DomainReservation, ProcessGroup, ros_env


@contextlib.contextmanager
def ros_processes(tmp_path, grace_s: float = 3.0):
    """Yield a ProcessGroup on a private, loopback-only ROS domain; stop it by PID after."""
    reservation = DomainReservation()
    group = ProcessGroup(env=ros_env(reservation.domain_id), log_dir=str(tmp_path / 'logs'),
                         grace_s=grace_s)
    try:
        yield group
    finally:
        group.stop()
        reservation.release()


@contextlib.contextmanager
def rclpy_in_process(monkeypatch, args=None):
    """rclpy initialised in this process on a private, loopback-only domain (its id
    yielded), with command-line ``args`` (``['--ros-args', '-p', ...]``); shut down and
    the domain released after."""
    import rclpy
    reservation = DomainReservation()
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    rclpy.init(args=args, domain_id=reservation.domain_id)
    try:
        yield reservation.domain_id
    finally:
        rclpy.shutdown()
        reservation.release()


def fix_message(frame: str, stamp: int, x: float, y: float = 0.0, heading: float = 0.0,
                var: float = 4e-4, heading_var: float = 1e-3):
    """A geometry_msgs/PoseWithCovarianceStamped fix stamped ``stamp`` [ns] at (x, y,
    heading), position variance ``var`` [m^2] on each axis."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from wasser_agent.stamps import time_msg, yaw_quaternion
    fix = PoseWithCovarianceStamped()
    fix.header.stamp, fix.header.frame_id = time_msg(stamp), frame
    fix.pose.pose.position.x, fix.pose.pose.position.y = float(x), float(y)
    fix.pose.pose.orientation.z, fix.pose.pose.orientation.w = yaw_quaternion(heading)
    cov = [0.0] * 36
    cov[0] = cov[7] = var
    cov[35] = heading_var
    fix.pose.covariance = cov
    return fix


def live_processes():
    """(pid, argv) of every live, non-zombie process but this one, from /proc."""
    for entry in os.listdir('/proc'):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            cmd = open(f'/proc/{entry}/cmdline', 'rb').read().split(b'\0')
            state = open(f'/proc/{entry}/stat', 'rb').read().split(b')')[-1].split()[0]
        except OSError:
            continue
        if state != b'Z':
            yield int(entry), cmd
