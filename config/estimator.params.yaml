# Example parameters of estimator_node (DESIGN §5), one block per node:
#
#   ros2 run sandwich_estimator estimator_node --ros-args \
#       --params-file $(ros2 pkg prefix sandwich_estimator)/share/sandwich_estimator/config/estimator.params.yaml
#
# On a rig, put each axis in its own namespace and remap joint_states to the rig's topic:
#
#   ros2 run sandwich_estimator estimator_node --ros-args -r __ns:=/x_axis \
#       -r joint_states:=/rig/joint_states --params-file estimator.params.yaml
#
# `/**` matches the node in any namespace. Doubles must be written as doubles (1.0, not 1):
# ROS 2 parameters are typed. Read-only parameters are set here or with -p at start-up.
/**:
  ros__parameters:
    model: xaxis            # built-in name (xaxis, paper_sim) or the path of a model YAML file (read-only)
    joint: x_axis           # the joint picked by name from joint_states (read-only)
    filter: imm             # imm (default: most accurate that keeps up, ~0.4 ms/sample) | mkf | mkf_paper | kf | mkf_aug | pf (read-only)
                            # imm and pf also publish ~/zone_probabilities; kf has no zone and publishes ~/zone 0
    q: 0.0                  # filter process noise Q = q·I; 0: the model's noise.Q (read-only)
    r: 0.0                  # filter measurement noise R, model units²; 0: the model's noise.R (read-only)
    gap_factor: 1.5         # a stamp step above 1.5 sample times counts as lost samples
    max_fill: 1000          # at most this many predict steps fill a gap, else re-initialise
    qos: reliable           # reliable | sensor_data (best effort, for sensor-data publishers; read-only)
    qos_depth: 1000         # history depth of the reliable subscription and of the outputs (read-only)
    diagnostics_period: 1.0 # s between /diagnostics messages
    stale_timeout: 2.0      # s without samples (node clock; sim time with use_sim_time) before /diagnostics reports STALE
    nis_gate: 0.0           # innovation gate on nu²/S, e.g. 8.81 (chi²₁ 99.7 %): above it a sample is an outlier, predicted only; 0: off (read-only)
    gate_limit: 50          # after this many outliers in a row, P is inflated and the sample used (counted as inflations; read-only)
    psd_every: 16           # every this many steps P must pass a PSD (Cholesky) test, else re-initialise; 0: never (read-only)
    backward_restart: 1.0   # s: a clock jump back, or stamps back (3 in a row), by more than this restart the filter; 0: never (read-only)
