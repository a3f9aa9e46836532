"""Closed runs the estimator tests share: an exact model, a moving arm, a wrong start."""

from manip_observer.pipeline import EstimationPipeline
from manip_observer.plant import Plant
import numpy as np


def wrong_start_errors(arm, estimator: str, gains, duration: float) -> np.ndarray:
    """
    Return |v^ - v| per 150 Hz sample of an estimator started at v^ = 0 on a moving arm.

    The plant is the estimator's own model (exact), started at q = 0 with q' = (0.8, -0.6)
    rad/s and driven by gravity compensation plus a sine effort; the pipeline gets every
    sample and every effort.

    :param arm: the model (plant and estimator alike)
    :param estimator: the estimator's name
    :param gains: its gains
    :param duration: s
    """
    plant = Plant(arm, np.zeros(2), np.array([0.8, -0.6]), 1500.0)
    pipe = EstimationPipeline(arm, estimator, gains)
    errs = []
    for k in range(int(duration * 1500) + 1):
        t = k / 1500.0
        if k % 10 == 0:
            errs.append(np.abs(pipe.add_joint_state(t, arm.joint_names, plant.q).v - plant.v))
        tau = arm.gravity(plant.q) + np.array([10.0 * np.sin(2 * t), 3.0 * np.sin(4 * t)])
        pipe.add_effort(t, tau)
        plant.step(tau)
    return np.array(errs)
