# X-Y macro-platform, X axis: Li, Tan, Dong, Li (2016), eq. (22)-(24).
# u: drive voltage in V; y: load velocity in mm/s; T = 20 ms.
# The rig's noise levels are not given in the paper; Q and R below are the
# middle noise level of DESIGN §2 (Q = 1e-4·I, R = 1e-3).
name: xaxis
sample_time: 0.02
velocity_scale: 1000.0    # model units (mm/s) per m/s of JointState.velocity
L1: {A: [[0.0, 1.0], [0.4084, 0.0943]], B: [0.1589, 0.2581], C: [1.0, 0.0]}
backlash: {m1: 1.0, m2: 0.9895, D1: 0.1119, D2: 0.1486}
L2: {A: [[0.0, 1.0], [0.4981, 0.4771]], B: [1.0, 0.63], C: [1.0, 0.0]}
noise: {Q: 1.0e-4, R: 1.0e-3}
initial: {x: [0.0, 0.0, 0.0, 0.0], P: 1.0e6}
excitation: square_sine
