# Every robot's belief of one lockstep step, gathered by the belief relay
# (wasser_agent/belief_relay_node.py) from the robots' own `belief` topics, so that an
# agent receives its teammates' beliefs in one message instead of N - 1.
#
# Column form: entry i of every array below is one robot's wasser_msgs/Belief (the
# field of the same name; matrices row-major, 4 values per robot, meeting points 2),
# ascending robot_id, one entry per robot that published step k. Arrays of numbers
# decode in one copy each, where a Belief[] decoded field by field (about 11 us per
# belief in rclpy, docs/performance.md).
# Frame and units: those of each Belief.

std_msgs/Header header        # stamp: the step's stamp (the beliefs' own)
uint64 step                   # lockstep step index k of every belief below

uint32[] robot_id             # Belief.robot_id
string[] frame_id             # Belief.header.frame_id
int32[] stamp_sec             # Belief.header.stamp.sec
uint32[] stamp_nanosec        # Belief.header.stamp.nanosec
float64[] x                   # [m]
float64[] y                   # [m]
float64[] covariance          # [m^2], 4 per robot
float64[] heading             # [rad]
float64[] heading_variance    # [rad^2]
bool[] covariance_clamped
float64[] fix_x               # [m]
float64[] fix_y               # [m]
float64[] fix_covariance      # [m^2], 4 per robot
float64[] meeting_point       # [m], 2 per robot
