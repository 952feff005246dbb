# harl's reward label of one camera frame: harl.v1.RewardLabel (proto/harl/v1/reward.proto)
# as a ROS 2 message, written by `harl label --label-encoding cdr`.

# Time of the camera frame (its log_time).
builtin_interfaces/Time timestamp
# R = safety + efficiency + smoothness.
float64 reward
# g_safe.
float64 safety
# g_eff.
float64 efficiency
# g_smooth.
float64 smoothness
# The adaptive safety flag c_t.
bool unsafe
# P_t, the sigmoid of the total risk.
float64 risk_probability
# F_t = F_p + F_c + F_h.
float64 risk_total
# F_p, pedestrian presence.
float64 risk_pedestrian
# F_c, zebra crossing presence.
float64 risk_crossing
# F_h, pedestrian history.
float64 risk_history
# v_t in m/s, interpolated at the frame's time.
float64 speed_mps
# a_t in m/s^2, interpolated at the frame's time.
float64 acceleration_mps2
# dt_t in seconds.
float64 dt_s
# d_t in metres; empty when no pedestrian is in view.
float64[<=1] pedestrian_distance_m
# The action taken at this frame, in [-1, 1]; empty when the log has none.
float64[<=1] action
