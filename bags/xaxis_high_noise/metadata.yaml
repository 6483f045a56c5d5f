rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    sandwich_estimator.command: sandwich make-bags --only xaxis_high_noise
    sandwich_estimator.kind: experiment
    sandwich_estimator.model: '{"L1": {"A": [[0.0, 1.0], [0.4084, 0.0943]], "B": [0.1589,
      0.2581], "C": [1.0, 0.0]}, "L2": {"A": [[0.0, 1.0], [0.4981, 0.4771]], "B":
      [1.0, 0.63], "C": [1.0, 0.0]}, "backlash": {"D1": 0.1119, "D2": 0.1486, "m1":
      1.0, "m2": 0.9895}, "excitation": "square_sine", "initial": {"P": [[1000000.0,
      0.0, 0.0, 0.0], [0.0, 1000000.0, 0.0, 0.0], [0.0, 0.0, 1000000.0, 0.0], [0.0,
      0.0, 0.0, 1000000.0]], "x": [0.0, 0.0, 0.0, 0.0]}, "name": "xaxis", "noise":
      {"Q": [[0.001, 0.0, 0.0, 0.0], [0.0, 0.001, 0.0, 0.0], [0.0, 0.0, 0.001, 0.0],
      [0.0, 0.0, 0.0, 0.001]], "R": 0.01}, "sample_time": 0.02, "velocity_scale":
      1000.0}'
    sandwich_estimator.scenario: xaxis_high_noise
    sandwich_estimator.seed: '0'
  duration:
    nanoseconds: 119980000000
  files:
  - duration:
      nanoseconds: 119980000000
    message_count: 24000
    path: xaxis_high_noise.mcap
    starting_time:
      nanoseconds_since_epoch: 1451606400000000000
  message_count: 24000
  relative_file_paths:
  - xaxis_high_noise.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1451606400000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 6000
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 6000
    topic_metadata:
      name: /truth/state
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 6000
    topic_metadata:
      name: /truth/zone
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/UInt8
      type_description_hash: 
        RIHS01_6138bd83d8c3569cb80a667db03cfc1629f529fee79d944c39c34e352e72f010
  - message_count: 6000
    topic_metadata:
      name: /truth/backlash_output
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  version: 9
