# A further test model (issue 7), not from the paper: n1 = 3, n2 = 2.
# L1: a third-order drive (poles 0.7, 0.4, -0.2, companion form, DC gain 1.57), then a
# wide backlash (m1 = 0.9, m2 = 1.1, D1 = 0.25, D2 = 0.2), then a lightly coupled
# second-order load (poles 0.65 ± 0.13i).  Input: the square wave plus sine of DESIGN §3.
name: motor3_load2
sample_time: 0.05
velocity_scale: 1.0
L1:
  A: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-0.056, -0.06, 0.9]]
  B: [0.0, 0.0, 0.2]
  C: [1.0, 0.5, 0.2]
backlash: {m1: 0.9, m2: 1.1, D1: 0.25, D2: 0.2}
L2: {A: [[0.6, 0.2], [-0.1, 0.7]], B: [0.4, 0.2], C: [0.5, 1.0]}
noise: {Q: 1.0e-5, R: 1.0e-3}
initial: {x: [0.0, 0.0, 0.0, 0.0, 0.0], P: 1.0e6}
excitation: square_sine
