# The paper's simulation example: Li, Tan, Dong, Li (2016), eq. (15)-(21).
# u_k = 5 sin(0.05 k), T = 0.1 s, Q = 0.005·I4, R = 0.0002, x̂0 = 0.5·1, P0 = 1e6·I4.
name: paper_sim
sample_time: 0.1
velocity_scale: 1.0
L1: {A: [[0.25, 0.0], [0.1, 0.75]], B: [0.05, 0.0], C: [0.4, 0.5]}
backlash: {m1: 0.8, m2: 1.0, D1: 0.01, D2: 0.03}
L2: {A: [[0.5, 0.0], [0.3, 0.4]], B: [0.9, 0.0], C: [0.3, 0.2]}
noise: {Q: 0.005, R: 0.0002}
initial: {x: [0.5, 0.5, 0.5, 0.5], P: 1.0e6}
excitation: sine
