"""Several agents in one process, each still its own node in its own namespace.

For large teams: an agent process costs ~170 MB of memory (a Python interpreter,
rclpy and a DDS participant), so N = 50 in separate processes needs 8.5 GB. Here K
agents share one interpreter and one executor; topics, parameters and behaviour are
exactly those of K separate ``agent_node`` processes, except that

- the agents of the process hand each other their beliefs in process
  (``local_beliefs``, default true): each still publishes its belief (for the bag and
  the robots elsewhere), but none subscribes to the others', so a step costs K (K - 1)
  DDS deliveries and callbacks fewer; a belief is checked once for all of them;
- their estimators, laws and filters are rows of one
  :class:`wasser_agent.team_kernel.TeamKernel` (``batch``, default true): the agents
  that have their step's inputs when the executor is done with a callback, and no
  other agent of the process still waiting for its own, decide in one kernel call.
  A robot's numbers do not depend on the batch (test_team_kernel), so a lockstep run
  still equals the reference runner.

(docs/performance.md, "How beliefs travel" and "One kernel per process").

    python -m wasser_agent.team_node --ros-args --params-file agents.yaml \\
        -p robot_ids:=[0,1,2,3] -p lockstep:=true -p use_sim_time:=true
"""
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException

from wasser_agent.agent_core import AgentCore, decide_together
from wasser_agent.agent_node import AgentNode
from wasser_agent.ros_spin import make_executor, spin_until
from wasser_agent.team_kernel import TeamKernel


class SharedKernel:
    """``make_core`` of the agents of one process: rows of one TeamKernel.

    The kernel is built from the first agent's configuration; an agent whose
    parameters differ from it gets a kernel of its own (it then decides alone).
    """

    def __init__(self, ids):
        self.ids = [int(i) for i in ids]
        self.kernel = None

    def __call__(self, robot_id, config):
        if self.kernel is None:
            self.kernel = TeamKernel(config, self.ids)
        if config != self.kernel.config:
            return AgentCore(robot_id, config)
        return AgentCore(robot_id, config, self.kernel, self.ids.index(int(robot_id)))


class BatchDecider:
    """Decides the submitted agents of a process together (the node's ``batch``)."""

    def __init__(self, nodes):
        self.nodes = nodes
        self.queue = []         # (node, step, decision inputs)
        self.calls = 0          # kernel calls, and decisions made in them
        self.decisions = 0

    def submit(self, node, step, inputs):
        self.queue.append((node, step, inputs))

    def settle(self):
        """Decide the queue unless an agent of the process still waits for its inputs.

        Called when the executor is done with a callback; an agent whose step has not
        begun (its fix has not come) does not hold the others back.
        """
        if not self.queue or any(n._pending is not None for n in self.nodes):
            return
        queue, self.queue = self.queue, []
        by_kernel = {}
        for item in queue:
            by_kernel.setdefault(id(item[0].core.kernel), []).append(item)
        for items in by_kernel.values():
            decisions = decide_together([node.core for node, _, _ in items],
                                        [inputs for _, _, inputs in items])
            self.calls += 1
            self.decisions += len(items)
            for (node, step, _), d in zip(items, decisions):
                node.act(step, d)


def main(args=None):
    """Spin the agents named by ``robot_ids`` until shutdown."""
    rclpy.init(args=args)
    nodes = []
    holder = None
    decider = None
    try:
        holder = rclpy.create_node('agent_team')
        ids = holder.declare_parameter('robot_ids', [0], ParameterDescriptor(
            description='robots whose agents run in this process', read_only=True)).value
        local = holder.declare_parameter('local_beliefs', True, ParameterDescriptor(
            description="hand the process' agents each other's beliefs in process instead "
                        'of through DDS', read_only=True)).value
        batch = holder.declare_parameter('batch', True, ParameterDescriptor(
            description="step the process' agents as rows of one kernel, deciding together "
                        'those whose inputs are in', read_only=True)).value
        make_core = SharedKernel(ids) if batch else None
        nodes = [AgentNode(robot_id=i, namespace=f'/robot_{i}',
                           local_ids=ids if local else (), make_core=make_core) for i in ids]
        if batch:
            decider = BatchDecider(nodes)
            for node in nodes:
                node.batch = decider
        if local:
            def share(sender, belief):
                # Checked once: every check but the stamp's is the same for each agent.
                pre = None
                for node in nodes:
                    if node.robot_id != sender:
                        if pre is None:
                            pre = node.check_belief(belief, sender)
                        node.receive_belief(sender, belief, pre)
            for node in nodes:
                node.share_belief = share
        executor = make_executor(nodes[0])
        for node in nodes[1:]:
            executor.add_node(node)
        spin_until(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if decider is not None and decider.decisions:
            print(f'agents {[n.robot_id for n in nodes]}: {decider.decisions} decisions in '
                  f'{decider.calls} kernel calls', flush=True)
        for node in nodes:
            if node.summary():
                print(node.summary(), flush=True)
            node.destroy_node()
        if holder is not None:
            holder.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
