# Robots file of the real-robot bridge (wasser_sim.bridge_node): a team of four
# TurtleBot3-class robots localized by AMCL or robot_localization in one shared map.
# Copy it, change the topics to what `ros2 topic list` shows on your robots, and pass it
# with --robots-file.  Every field is checked on load; an error names the field
# (robots.2.command_type ...).  Units: metres, seconds, radians (REP 103).

# -- the whole team ----------------------------------------------------------------------
sensing_range: 1.2        # R_s [m]: robots this close detect each other (the agents' too)
v_max: 0.22               # linear speed limit [m/s] (TurtleBot3 Burger: 0.22)
omega_max: 2.84           # angular speed limit [rad/s] (TurtleBot3 Burger: 2.84)
watchdog_timeout: 0.5     # a robot whose agent is silent this long is commanded zero [s]
rate: 30.0                # fixes, detections and /clock per second [Hz]; dt = 1 / rate
frame: map                # the common world frame of every localization ('' accepts any)
# optional (defaults shown)
localization_timeout: 1.0   # an older localization is not sent to the agent [s]
detections_timeout: 0.5     # older on-board detections give way to computed ones [s]
estop_topic: /wasser/estop  # std_msgs/Bool: true = stop every robot until false
min_position_std: 0.005     # floor of the reported position std [m] (odometry often says 0)
min_heading_std: 0.01       # floor of the reported heading std [rad]

# -- per robot id: ids 0 .. N-1, robot i is the agent /robot_<i> --------------------------
# localization_type: odometry (nav_msgs/msg/Odometry) or
#                    pose_with_covariance (geometry_msgs/msg/PoseWithCovarianceStamped)
# command_type:      twist (geometry_msgs/msg/Twist) or twist_stamped (TwistStamped)
# optional:          detections_topic (wasser_msgs/Detections from an on-board sensor;
#                    default: computed within R_s from the localized positions),
#                    ground_truth_topic + ground_truth_type (a true pose such as mocap,
#                    recorded as ground truth; default: the localization),
#                    command_frame (frame_id of TwistStamped commands; default base_link)
robots:
  0:
    localization_topic: /tb3_0/amcl_pose
    localization_type: pose_with_covariance
    command_topic: /tb3_0/cmd_vel
    command_type: twist
  1:
    localization_topic: /tb3_1/amcl_pose
    localization_type: pose_with_covariance
    command_topic: /tb3_1/cmd_vel
    command_type: twist
  2:
    # robot_localization's EKF fusing wheels, IMU and a map-frame pose source
    localization_topic: /tb3_2/odometry/filtered
    localization_type: odometry
    command_topic: /tb3_2/cmd_vel
    command_type: twist
  3:
    localization_topic: /tb3_3/amcl_pose
    localization_type: pose_with_covariance
    command_topic: /tb3_3/cmd_vel
    command_type: twist_stamped     # e.g. a base driven through a stamped cmd_vel
    command_frame: tb3_3/base_link
