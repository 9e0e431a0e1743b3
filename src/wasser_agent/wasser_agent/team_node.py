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
        -p robot_ids:=[0,1,2,3] -p lockstep:=true -p use_sim_time:=false
"""
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException

from wasser_agent.agent_core import AgentCore, decide_together, fuse_together
from wasser_agent.agent_node import PROCESS_CPU, AgentNode, log_state_on_sigusr1
from wasser_agent.belief_relay_node import team_beliefs_bytes, team_beliefs_qos
from wasser_agent.inputs import QUATERNION, check_stamp
from wasser_agent.ros_spin import make_executor, spin_until
from wasser_agent.stamps import stamp_ns
from wasser_agent.team_kernel import TeamKernel
from wasser_msgs.msg import TeamBeliefs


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


class LocalBeliefs:
    """The beliefs the agents of one process publish, handed over in process.

    Each belief is checked once (every check comes out the same for each receiver:
    a teammate's id is never theirs, and its stamps only grow) and kept as its
    robot's latest.  An agent reads those of the robots it detects from here
    (``AgentNode._held_beliefs``) and is told when one it waits for is published
    (:meth:`wait`): nothing is handed over per receiver, where N (N - 1) handovers a
    step cost 0.6 ms per agent at N = 50.  An agent with injected belief faults
    (``belief_loss``, ``belief_delay``) takes each belief through them instead
    (:meth:`pull`, and handed over as published).
    """

    def __init__(self, nodes):
        self.nodes = {n.robot_id: n for n in nodes}
        # Who checks robot j's beliefs: any agent but j (j's own would refuse its id).
        self.checker = {j: next((n for n in nodes if n.robot_id != j), None)
                        for j in self.nodes}
        self.latest = {}        # robot id -> (Belief, (checked, reason, now), stamp, step)
        #: robot id -> (stamp, step, CheckedBelief) of its latest belief that passed every
        #: check, the stamp's included, and the reason its latest did not (or None).
        self.good = {}
        self.refused = {}
        self.waiters = {}       # robot id -> {agent: None} waiting for its next belief

    def publish(self, sender: int, belief):
        """``share_belief`` of the agents: keep ``belief`` and tell its waiters."""
        checker = self.checker[sender]
        if checker is None:
            return              # alone in the process: nobody here takes it
        # Its sender's clock: an agent of this process never stamps ahead of its own, and
        # another agent's (in lockstep its steps') may lag behind it.
        now = self.nodes[sender].now_ns()
        pre = (*checker.check_belief(belief, sender), now)
        stamp, step = stamp_ns(belief.header.stamp), int(belief.step)
        self.latest[sender] = (belief, pre, stamp, step)
        reason = pre[1]
        if reason is None:
            last = self.good.get(sender)
            reason = check_stamp(stamp, last[0] if last else None, now)
        self.refused[sender] = reason
        if reason is None:
            self.good[sender] = (stamp, step, pre[0])
        for waiter in self.waiters.pop(sender, ()):
            waiter.take_local(sender, stamp, step, pre)

    def pull(self, node, ids):
        """Hand ``node`` (with belief faults) the latest belief of each robot of ``ids``
        in process that it has not had yet."""
        latest, mine = self.latest, node._latest
        for j in ids:
            got = latest.get(j)
            if got is None or j == node.robot_id:
                continue
            last = mine.get(j)
            if last is None or last[0] < got[2]:
                node.take_local(j, got[2], got[3], got[1])

    def wait(self, node, ids):
        """Tell ``node`` of (or hand it) the next belief of each robot of ``ids`` here."""
        for j in ids:
            if j in self.nodes and j != node.robot_id:
                self.waiters.setdefault(j, {})[node] = None


#: Lockstep: a process fuses its agents' fixes once all of them have their step's
#: fix and detections, or this long after the first did [s] (an agent whose fix
#: was refused, or never came, does not hold the others longer).
FUSE_WAIT_S = 0.02
#: Real time: a fix waits at most this long [s] for the fixes expected with it
#: (those of the agents whose previous fixes shared a stamp with its previous one).
#: The settle timer's period bounds how late past it the batch goes.
NOW_WAIT_S = 0.002


class BatchDecider:
    """Fuses and decides the agents of a process together (each node's ``batch``).

    Lockstep: an agent with its step's fix and detections asks to be fused
    (:meth:`request_fuse`); once every agent of the process has asked (or
    ``FUSE_WAIT_S`` after the first), their fixes are fused in one kernel call and
    each publishes its belief and begins its step.  An agent with its neighbours'
    beliefs in submits its decision inputs (:meth:`submit`); once no agent of the
    process is still fusing or waiting, the submitted ones are decided in one call.

    Real time: a fix (:meth:`request_now`) is fused and decided with the fixes
    expected with it, in one call each: those of the agents whose previous fixes
    had the same stamp as its previous one (a simulator or a motion-capture system
    sends a team's fixes of one instant together), or whatever has come
    ``NOW_WAIT_S`` after it.  A robot whose fixes come at their own times expects
    no one and is decided at once.  The commands go out first, then the statuses
    and beliefs.
    :meth:`settle` runs when the executor is done with a callback (and on a timer).
    """

    def __init__(self, nodes):
        self.nodes = nodes
        self.queue = []         # (node, step, decision inputs)
        self.fuse_queue = []    # (node, fix, detections)
        #: (publisher, belief) the agents hold back until this settle's decisions are
        #: out: set as their ``outbox`` when the whole team is in this process.
        self.outbox = []
        self.fuse_since = 0.0   # steady time of the oldest fuse request [s]
        self.calls = 0          # decide calls, and decisions made in them
        self.decisions = 0
        self.fuse_calls = 0     # fuse calls, and fixes fused in them
        self.fused = 0
        self.now_queue = {}     # real time: node -> fix, in arrival order (request_now)
        self.now_since = 0.0    # steady time of the first of them [s]
        self.now_expected = ()  # the agents whose fixes the first expects
        self._last_stamp = {}   # node -> stamp [ns] of its previous real-time fix
        #: Publisher of the process's beliefs of each step in one TeamBeliefs (the whole
        #: team here: build_team's ``team_beliefs_topic``), or None.
        self.team_pub = None

    def request_now(self, node, fix):
        """Real time: fuse and decide ``fix`` with those expected with it."""
        if node in self.now_queue:
            self.fuse_now()      # its previous fix first: one row per call
        stamp = stamp_ns(fix.header.stamp)
        if not self.now_queue:
            self.now_since = time.monotonic()
            prev = self._last_stamp.get(node)
            self.now_expected = [n for n, s in self._last_stamp.items()
                                 if s == prev and n is not node]
        self._last_stamp[node] = stamp
        self.now_queue[node] = fix

    def request_fuse(self, node, fix, det):
        if not self.fuse_queue:
            self.fuse_since = time.monotonic()
        self.fuse_queue.append((node, fix, det))

    def submit(self, node, step, inputs):
        self.queue.append((node, step, inputs))

    def settle(self):
        """Fuse the fuse requests when complete or old; decide the queue unless an
        agent of the process is still fusing or waiting for its neighbours' beliefs.

        An agent whose step has not begun (its fix has not come) holds no one back.
        """
        if self.fuse_queue and (len(self.fuse_queue) >= len(self.nodes)
                                or time.monotonic() - self.fuse_since > FUSE_WAIT_S):
            self.fuse()
        if self.now_queue and (all(n in self.now_queue for n in self.now_expected)
                               or time.monotonic() - self.now_since > NOW_WAIT_S):
            self.fuse_now()
        if self.queue and not any(n._pending is not None or n._fusing for n in self.nodes):
            self.decide()
        if self.outbox:
            held = self.outbox[:]
            del self.outbox[:]          # the agents hold this very list
            for pub, msg in held:
                pub.publish(msg)

    def decide(self):
        """Decide the submitted agents, a kernel call per kernel; each publishes its
        command, then each its status."""
        queue, self.queue = self.queue, []
        made = []
        for items in _by_kernel(queue):
            decisions = decide_together([node.core for node, _, _ in items],
                                        [inputs for _, _, inputs in items])
            self.calls += 1
            self.decisions += len(items)
            for (node, step, _), d in zip(items, decisions):
                made.append((node, step, d, node.act(step, d, report=False)))
        for node, step, d, cmd in made:
            node.report(step, d, cmd)
        for node, _, _, _ in made:
            node._deciding = False
        for node, _, _, _ in made:
            if node.lockstep:
                node._try_start_step()      # its next step's inputs may have come

    def fuse_now(self):
        """Real time: fuse the queued fixes in one call, decide in one call, then publish
        the commands, the statuses and the beliefs.

        Each agent decides with the latest beliefs of the others it has when its fix
        comes (those of the previous instant), as agents in processes of their own do:
        handing this instant's over first would hold every command back by it.
        """
        queue, self.now_queue = list(self.now_queue.items()), {}
        done = self._fuse_all(queue)
        fused = []
        for node, fix in queue:
            belief = node._fuse(fix, node._step_rt, publish=False, done=done[id(node)])
            if belief is not None:
                node._decide(node._step_rt, node._latest_detections)
                fused.append((node, belief))
        self.decide()
        for node, belief in fused:
            node._publish_belief(belief)
            node._step_rt += 1
        self._publish_team([belief for _, belief in fused])

    def fuse(self):
        """Fuse the requested fixes, a kernel call per kernel; then each agent publishes
        its belief (handed to the others in process) and begins its step."""
        queue, self.fuse_queue = self.fuse_queue, []
        done = self._fuse_all(queue)
        # Every belief out (and on the board) before any agent begins its step.
        begun, beliefs = [], []
        for node, fix, det in queue:
            node._fusing = False
            belief = node._fuse(fix, int(det.step), done=done[id(node)])
            if belief is not None:
                begun.append((node, det))
                beliefs.append(belief)
        self._publish_team(beliefs)
        for node, det in begun:
            node.begin_step(int(det.step), det)

    def _publish_team(self, beliefs):
        """The ``team_pub`` TeamBeliefs of ``beliefs`` (belief records), one a step,
        ascending robot id; held back with the agents' own beliefs in the ``outbox``
        (the team_pub is there only with the whole team here, which the outbox serves)."""
        if self.team_pub is None or not beliefs:
            return
        by_step = {}
        for b in beliefs:
            by_step.setdefault(int(b.step), []).append(b)
        for step in sorted(by_step):
            team = sorted(by_step[step], key=lambda b: int(b.robot_id))
            self.outbox.append((self.team_pub, team_beliefs_bytes(step, team)))

    def _fuse_all(self, queue):
        """Fuse the fixes of ``queue`` ((node, fix, ...) items), a kernel call per
        kernel: {id(node): (estimator resets before, outcome)} for ``AgentNode._fuse``."""
        done = {}
        for items in _by_kernel(queue):
            resets = [node.core.estimator_resets for node, *_ in items]
            inputs = [node.fix_inputs(fix) for node, fix, *_ in items]
            # A re-sent fix is not fused (AgentNode._fuse holds its step).
            held = [node.repeats(fix) for node, fix, *_ in items]
            unit = [k for k, (_, ok) in enumerate(inputs) if ok and not held[k]]
            outcomes = [None] * len(items)
            if unit:
                fused = fuse_together([items[k][0].core for k in unit],
                                      [inputs[k][0] for k in unit])
                self.fuse_calls += 1
                self.fused += len(unit)
                for k, outcome in zip(unit, fused):
                    outcomes[k] = outcome
            for k, (node, *_) in enumerate(items):
                if outcomes[k] is None and not held[k]:
                    # Not a unit quaternion: the prediction only.
                    try:
                        outcomes[k] = node.core.refuse_fix(QUATERNION)
                    except ValueError as exc:
                        outcomes[k] = exc
                done[id(node)] = (resets[k], outcomes[k])
        return done


def _by_kernel(items):
    """``items`` (node first) grouped by their agents' kernel, in order."""
    groups = {}
    for item in items:
        groups.setdefault(id(item[0].core.kernel), []).append(item)
    return list(groups.values())


def build_team(ids, local: bool = True, batch: bool = True, team_beliefs_topic: str = ''):
    """(agents, BatchDecider or None): the agents of robots ``ids`` for one process,
    wired to each other as :func:`main` spins them (``local``: the in-process board,
    ``batch``: one kernel and its decider; ``team_beliefs_topic``: with the whole team
    in this process and ``batch``, each step's beliefs also go out there in one
    TeamBeliefs). rclpy must be initialised."""
    make_core = SharedKernel(ids) if batch else None
    nodes = []
    try:
        for i in ids:
            nodes.append(AgentNode(robot_id=i, namespace=f'/robot_{i}',
                                   local_ids=ids if local else (), make_core=make_core))
    except BaseException:
        for node in nodes:
            node.destroy_node()
        raise
    decider = None
    if batch:
        hold = {n.robot_id for n in nodes} == set(range(nodes[0].config.n_robots))
        decider = BatchDecider(nodes)
        for node in nodes:
            node.batch = decider
            if hold:
                # No agent elsewhere waits for them: the team's own beliefs go out
                # after its commands, not before.
                node.outbox = decider.outbox
        # A fuse request left waiting for an agent whose fix never comes (on an agent:
        # the holder is not spun).
        nodes[0].create_timer(0.005, decider.settle,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        if hold and team_beliefs_topic:
            decider.team_pub = nodes[0].create_publisher(TeamBeliefs, team_beliefs_topic,
                                                         team_beliefs_qos())
    if local:
        board = LocalBeliefs(nodes)
        for node in nodes:
            node.share_belief = board.publish
            node.local_board = board
    return nodes, decider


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
        team_topic = holder.declare_parameter('publish_team_beliefs', '', ParameterDescriptor(
            description="with the whole team in this process: publish each step's beliefs "
                        'in one wasser_msgs/TeamBeliefs on this topic too (a monitor takes '
                        "them so); empty: none", read_only=True)).value
        nodes, decider = build_team(ids, local, batch, team_topic)
        log_state_on_sigusr1(nodes)
        executor = make_executor(nodes[0])
        for node in nodes[1:]:
            executor.add_node(node)
        spin_until(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        cpu_line = PROCESS_CPU.line()
        if cpu_line:
            print(cpu_line, flush=True)
        if decider is not None and decider.decisions:
            print(f'agents {[n.robot_id for n in nodes]}: {decider.decisions} decisions in '
                  f'{decider.calls} kernel calls, {decider.fused} fixes fused in '
                  f'{decider.fuse_calls}', flush=True)
        for node in nodes:
            if node.summary():
                print(node.summary(), flush=True)
            node.destroy_node()
        if holder is not None:
            holder.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
