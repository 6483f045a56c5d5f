# A further test model (issue 7), not from the paper: n1 = 1, n2 = 3.
# L1: a first-order drive (DC gain 1), then a backlash with unequal slopes and widths
# (m1 = 1.1, m2 = 0.9, D1 = 0.05, D2 = 0.08), then a third-order load with poles
# 0.6, 0.5, -0.3 in companion form.  Input: the square wave plus sine of DESIGN §3.
name: motor1_load3
sample_time: 0.01
velocity_scale: 1.0
L1: {A: [[0.9]], B: [0.1], C: [1.0]}
backlash: {m1: 1.1, m2: 0.9, D1: 0.05, D2: 0.08}
L2:
  A: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-0.09, 0.03, 0.8]]
  B: [0.5, 0.3, 0.2]
  C: [1.0, 0.0, 0.0]
noise: {Q: 1.0e-4, R: 1.0e-3}
initial: {x: [0.0, 0.0, 0.0, 0.0], P: 1.0e6}
excitation: square_sine
