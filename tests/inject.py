"""Faults injected into a simulator for tests that must see the governor's rare branches."""

from contextlib import contextmanager

import numpy as np


@contextmanager
def failed_periods(sim):
    """Every ``sim.step`` inside the block runs, then is taken back and reported failed
    (``VecStepInfo.failed``), as the integrator reports a period it could not make safe: the
    governor then brakes that period alone from its start."""
    step = sim.step
    every = np.ones(sim.num_envs, dtype=bool)

    def failing(*args, **kwargs):
        start = sim.state_array
        out = step(*args, **kwargs)
        sim.restore(start, every)  # a failed period leaves the state (and its report) where it was
        return out._replace(failed=every)

    sim.step = failing
    try:
        yield
    finally:
        sim.step = step
