"""The issue-8 rows: the records exactly as the shipped bags (bags.SCENARIOS, plant.simulate
seed 0 over model.excitation_input) and as test/test_identify.py::_further builds them."""
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import sandwich_estimator
from sandwich_estimator import bags
from sandwich_estimator.model import excitation_input, load_model
from sandwich_estimator.plant import simulate

MODELS = Path(sandwich_estimator.__file__).resolve().parent / 'models'
LEVELS = {'low': (1e-2, 1e-1), 'mid': (1.0, 1.0)}          # as test_identify.LEVELS
ROWS = ['xaxis_low_noise', 'xaxis_square_sine', 'xaxis_high_noise', 'paper_sim',
        'motor1_load3_low', 'motor1_load3_mid', 'motor3_load2_low', 'motor3_load2_mid']
TRAIN_FRACTION = 0.7


class Row(NamedTuple):
    name: str
    truth: Any
    u: np.ndarray
    y: np.ndarray
    x: np.ndarray
    n_train: int
    seed: int


def build_row(name: str, seed: int = 0) -> Row:
    if name in bags.SCENARIOS:
        sc = bags.SCENARIOS[name]
        truth = sc.build_model()
        N = sc.samples
        seed = sc.seed if seed == 0 else seed
    else:
        base, level = name.rsplit('_', 1)
        qf, rf = LEVELS[level]
        m = load_model(MODELS / f'{base}.yaml')
        truth = m.with_noise(Q=m.Q * qf, R=m.R * rf)
        N = 6000
    u = excitation_input(truth.excitation, N)
    sim = simulate(truth, u, seed=seed)
    return Row(name, truth, sim.u, sim.y, sim.x, round(TRAIN_FRACTION * N), seed)
