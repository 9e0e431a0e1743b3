# Gaussian belief N(m_i, C_i) over one robot's planar position, as published by its agent.
# Frame: header.frame_id is the common world frame (the scenario's `frame`, default "map",
# REP 105; axes as REP 103: x forward/east, y left/north, z up). Units: m, m^2, rad, rad^2.

std_msgs/Header header        # stamp: sim or robot time of the fix this belief incorporates
uint32 robot_id               # id of the robot this belief describes (namespace /robot_<id>)
uint64 step                   # lockstep step index k; in real-time mode a running counter

float64 x                     # mean position m_i x [m] in header.frame_id
float64 y                     # mean position m_i y [m] in header.frame_id
float64[4] covariance         # position covariance C_i [m^2], row-major 2x2 (xx, xy, yx, yy)
float64 heading               # mean heading theta_i [rad], in (-pi, pi], 0 along +x, CCW positive
float64 heading_variance      # variance of theta_i [rad^2]

bool covariance_clamped       # true when C_i's eigenvalues were clamped to Assumption 1's bounds

# The raw position fix this belief was updated with (what GPS-based baselines act on).
float64 fix_x                 # fix position x [m] in header.frame_id
float64 fix_y                 # fix position y [m] in header.frame_id
float64[4] fix_covariance     # fix covariance [m^2], row-major 2x2

# This robot's estimate of where the team meets (equal-neighbour averaging over the
# sensing graph, docs/safety.md eq. S5): where a 'spacing'-law rendezvous meets [m].
float64[2] meeting_point
