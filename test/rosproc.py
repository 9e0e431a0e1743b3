"""Shared helpers for tests that start real ROS processes."""
import contextlib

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
