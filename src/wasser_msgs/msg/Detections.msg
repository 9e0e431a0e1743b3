# Range-sensor detections of one robot at one step: the robots within its sensing range R_s.
# Published by the simulator (or the real-robot bridge) on /robot_<id>/detections.

std_msgs/Header header        # stamp: time of the measurement; frame_id: the world frame
uint32 robot_id               # the detecting robot
uint64 step                   # lockstep step index k of the measurement
float64 sensing_range         # R_s [m] the sensor used
uint32[] ids                  # detected robots, ascending
float64[] ranges              # measured range to each detected robot [m], same order as ids;
                              # empty when the sensor gives no ranges
