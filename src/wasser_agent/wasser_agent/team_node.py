"""Several agents in one process, each still its own node in its own namespace.

For large teams: an agent process costs ~170 MB of memory (a Python interpreter,
rclpy and a DDS participant), so N = 50 in separate processes needs 8.5 GB. Here K
agents share one interpreter and one executor; topics, parameters and behaviour are
exactly those of K separate ``agent_node`` processes, except that the agents of the
process hand each other their beliefs in process (``local_beliefs``, default true):
each still publishes its belief (for the bag and the robots elsewhere), but none
subscribes to the others', so a step costs K (K - 1) DDS deliveries and callbacks
fewer (docs/performance.md, "How beliefs travel").

    python -m wasser_agent.team_node --ros-args --params-file agents.yaml \\
        -p robot_ids:=[0,1,2,3] -p lockstep:=true -p use_sim_time:=true
"""
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException

from wasser_agent.agent_node import AgentNode
from wasser_agent.ros_spin import make_executor, spin_until


def main(args=None):
    """Spin the agents named by ``robot_ids`` until shutdown."""
    rclpy.init(args=args)
    nodes = []
    holder = None
    try:
        holder = rclpy.create_node('agent_team')
        ids = holder.declare_parameter('robot_ids', [0], ParameterDescriptor(
            description='robots whose agents run in this process', read_only=True)).value
        local = holder.declare_parameter('local_beliefs', True, ParameterDescriptor(
            description="hand the process' agents each other's beliefs in process instead "
                        'of through DDS', read_only=True)).value
        nodes = [AgentNode(robot_id=i, namespace=f'/robot_{i}',
                           local_ids=ids if local else ()) for i in ids]
        if local:
            def share(sender, belief):
                for node in nodes:
                    if node.robot_id != sender:
                        node.receive_belief(sender, belief)
            for node in nodes:
                node.share_belief = share
        executor = make_executor(nodes[0])
        for node in nodes[1:]:
            executor.add_node(node)
        spin_until(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            if node.summary():
                print(node.summary(), flush=True)
            node.destroy_node()
        if holder is not None:
            holder.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
