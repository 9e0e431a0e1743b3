# What one robot's chance-constrained CBF-QP safety filter (paper eqs. (7)-(11)) did at a step.
# Velocities are planar single-integrator velocities of the belief mean in the world frame [m/s].

std_msgs/Header header
uint32 robot_id
uint64 step

float64[2] u_nominal          # nominal input u_i^nom (x, y) [m/s] from the consensus/formation law
float64[2] u_applied          # filtered input u_i^* (x, y) [m/s] actually applied
float64 linear_velocity       # commanded unicycle v [m/s] after the Remark 2 mapping
float64 angular_velocity      # commanded unicycle omega [rad/s] after the Remark 2 mapping

# Number of constraints active (binding) at the returned input, by kind.
uint16 active_collision
uint16 active_connectivity
uint16 active_obstacle
uint16 active_boundary
uint16 active_speed

float64 min_barrier           # smallest barrier value h over all enforced constraints [m]
string solver_status          # "skipped" (nominal already safe), "solved" (exact QP), "recovery"
float64 solve_time_us         # wall time of the QP solve [us]
bool fallback                 # true when the CBF condition could not be met (recovery, bad input)
bool recovery                 # true on a recovery step (a barrier was negative; docs/safety.md)
float64 recovery_rate         # t in [0, 1]: violated barriers rise at t times their demanded rate
uint32 covariance_above_c_max # filter steps whose covariance exceeded Assumption 1's c_max

uint16 n_neighbors            # neighbours used this step
uint16 weight_saturations     # consensus weights saturated by the 1/(W2 - d_th) guard this step
uint32 rejected_messages      # input messages rejected since start (bad values, ids, stamps)

# Input plausibility gates (docs/safety.md, "Input plausibility gates"): inputs refused
# since start, per gate (each also counted in rejected_messages).
uint32 rejected_innovation      # fixes beyond the chi-square(2) innovation gate
uint32 rejected_outside_arena   # fixes outside the arena by more than arena_gate_margin
uint32 rejected_quaternion      # fixes whose orientation is not a unit quaternion
uint32 rejected_covariance      # fixes and beliefs with an eigenvalue beyond the factor gate
uint32 rejected_range_mismatch  # neighbour beliefs inconsistent with the measured range
uint32 estimator_resets         # EKF re-initialisations after gate_reset_after rejections
