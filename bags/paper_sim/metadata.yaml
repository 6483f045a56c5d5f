rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    sandwich_estimator.command: sandwich make-bags --only paper_sim
    sandwich_estimator.kind: experiment
    sandwich_estimator.model: '{"L1": {"A": [[0.25, 0.0], [0.1, 0.75]], "B": [0.05,
      0.0], "C": [0.4, 0.5]}, "L2": {"A": [[0.5, 0.0], [0.3, 0.4]], "B": [0.9, 0.0],
      "C": [0.3, 0.2]}, "backlash": {"D1": 0.01, "D2": 0.03, "m1": 0.8, "m2": 1.0},
      "excitation": "sine", "initial": {"P": [[1000000.0, 0.0, 0.0, 0.0], [0.0, 1000000.0,
      0.0, 0.0], [0.0, 0.0, 1000000.0, 0.0], [0.0, 0.0, 0.0, 1000000.0]], "x": [0.5,
      0.5, 0.5, 0.5]}, "name": "paper_sim", "noise": {"Q": [[0.005, 0.0, 0.0, 0.0],
      [0.0, 0.005, 0.0, 0.0], [0.0, 0.0, 0.005, 0.0], [0.0, 0.0, 0.0, 0.005]], "R":
      0.0002}, "sample_time": 0.1, "velocity_scale": 1.0}'
    sandwich_estimator.scenario: paper_sim
    sandwich_estimator.seed: '0'
  duration:
    nanoseconds: 199900000000
  files:
  - duration:
      nanoseconds: 199900000000
    message_count: 8000
    path: paper_sim.mcap
    starting_time:
      nanoseconds_since_epoch: 1451606400000000000
  message_count: 8000
  relative_file_paths:
  - paper_sim.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1451606400000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 2000
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 2000
    topic_metadata:
      name: /truth/state
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 2000
    topic_metadata:
      name: /truth/zone
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/UInt8
      type_description_hash: 
        RIHS01_6138bd83d8c3569cb80a667db03cfc1629f529fee79d944c39c34e352e72f010
  - message_count: 2000
    topic_metadata:
      name: /truth/backlash_output
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64
      type_description_hash: 
        RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  version: 9
