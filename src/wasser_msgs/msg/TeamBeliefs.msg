# Every robot's belief of one lockstep step, gathered by the belief relay
# (wasser_agent/belief_relay_node.py) from the robots' own `belief` topics, so that an
# agent receives its teammates' beliefs in one message instead of N - 1.
# Frame and units: those of each Belief.

std_msgs/Header header        # stamp: the step's stamp (the beliefs' own)
uint64 step                   # lockstep step index k of every belief below
Belief[] beliefs              # one per robot that published step k, ascending robot_id
