"""
A simulated identification run for the tests: the PUMA plant tracking a sum of sines.

The plant (:class:`manip_observer.core.plant.Plant`, 750 Hz as in run_experiment) follows
q_d(t) = q_c + sum_k (A / k) sin(k w t + phi_k) per joint under a 250 Hz computed-torque command
(the plant's own inverse dynamics plus PD on the true state: the data are what matter here, not
the controller); the 150 Hz positions carry the potentiometer's Gaussian noise.
"""

import math
from pathlib import Path

from manip_observer.bag.bagfile import BagWriter, float64_multi_array, joint_state
from manip_observer.core.plant import Plant
import numpy as np

CONTROL_RATE = 250.0   # Hz
SENSOR_RATE = 150.0    # Hz
PHYSICS_RATE = 750.0   # Hz: a common multiple of both


def excitation(n: int, amplitude: float, seed: int, base_hz: float = 0.1, harmonics: int = 5,
               still=()):
    """
    Return q_d(t), q_d'(t), q_d''(t) (rad, rad/s, rad/s^2) of a random sum of sines.

    The joints in ``still`` (indices) are held at their centre.
    """
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * math.pi, (harmonics, n))
    w = 2.0 * math.pi * base_hz * np.arange(1, harmonics + 1)   # rad/s
    amp = np.outer(amplitude / np.arange(1, harmonics + 1), np.ones(n))  # rad
    amp[:, list(still)] = 0.0
    centre = np.linspace(0.3, 0.8, n)                            # rad

    def at(t):
        arg = np.outer(w, np.ones(n)) * t + phase
        q = centre + np.sum(amp * np.sin(arg), axis=0)
        v = np.sum(amp * w[:, None] * np.cos(arg), axis=0)
        a = -np.sum(amp * (w * w)[:, None] * np.sin(arg), axis=0)
        return q, v, a
    return at


def simulate(arm, duration: float = 40.0, amplitude: float = 1.0, noise_deg: float = 0.0818,
             seed: int = 0, hydro=None, still=()):
    """
    Run the plant ``arm`` along the excitation and return the recorded signals.

    :param arm: the plant's model (the truth)
    :param duration: s
    :param amplitude: rad, the first harmonic's amplitude
    :param noise_deg: degrees, sigma of the position noise
    :param seed: the excitation's and the noise's seed
    :param hydro: the water around the plant (``HydroParams``), None: in air
    :param still: indices of the joints held at their centre
    :returns: dict with t (s), q (noisy, rad), q_true, v_true, t_cmd (s), cmd (N m) and
        effort (N m, the command held at each sample time)
    """
    n = arm.nv
    traj = excitation(n, amplitude, seed, still=still)
    q0, v0, _ = traj(0.0)
    plant = Plant(arm, q0, v0, physics_rate=PHYSICS_RATE, hydro=hydro)
    rng = np.random.default_rng(seed + 1000)
    sigma = math.radians(noise_deg)
    kp, kd = 400.0, 40.0  # N m/rad, N m s/rad on the true state
    steps = int(round(duration * PHYSICS_RATE))
    out = {k: [] for k in ('t', 'q', 'q_true', 'v_true', 't_cmd', 'cmd', 'effort')}
    tau = np.zeros(n)
    limit = np.where(arm.effort_limit > 0, arm.effort_limit, np.inf)
    for i in range(steps):
        t = i / PHYSICS_RATE
        # control at 250 Hz and sensing at 150 Hz on the 750 Hz grid (every 3rd / 5th step)
        if i % 3 == 0:
            qd, vd, ad = traj(t)
            a_cmd = ad + kp * (qd - plant.q) + kd * (vd - plant.v)
            tau = np.clip(arm.inverse_dynamics(plant.q, plant.v, a_cmd), -limit, limit)
            out['t_cmd'].append(t)
            out['cmd'].append(tau.copy())
        if i % 5 == 0:
            out['t'].append(t)
            out['q_true'].append(plant.q.copy())
            out['v_true'].append(plant.v.copy())
            out['q'].append(plant.q + sigma * rng.standard_normal(n))
            out['effort'].append(tau.copy())
        plant.step(tau)
    return {k: np.array(v) for k, v in out.items()}


def write_bag(path: Path, joints, run: dict, joint_effort: bool = False,
              with_commands: bool = True, truth: bool = False) -> Path:
    """
    Write ``run`` as a bag: /joint_states (noisy), /effort_controller/commands.

    :param path: the bag directory (must not exist)
    :param joints: joint names
    :param run: from :func:`simulate`
    :param joint_effort: fill joint_states' effort with the applied effort
    :param with_commands: write the command topic
    :param truth: write /joint_states_true (true position and velocity) too
    """
    offset_ns = 1_000_000_000  # stamps from 1 s (a zero stamp is not a valid one)
    msgs = []
    for k, t in enumerate(run['t']):
        ns = offset_ns + int(round(t * 1e9))
        effort = run['effort'][k] if joint_effort else ()
        msgs.append((ns, '/joint_states', joint_state(ns, joints, run['q'][k], (), effort)))
        if truth:
            msgs.append((ns, '/joint_states_true',
                         joint_state(ns, joints, run['q_true'][k], run['v_true'][k])))
    if with_commands:
        for k, t in enumerate(run['t_cmd']):
            ns = offset_ns + int(round(t * 1e9)) + 1000  # received 1 us after it is computed
            msgs.append((ns, '/effort_controller/commands', float64_multi_array(run['cmd'][k])))
    msgs.sort(key=lambda m: m[0])
    with BagWriter(path) as writer:
        writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        if truth:
            writer.add_topic('/joint_states_true', 'sensor_msgs/msg/JointState')
        if with_commands:
            writer.add_topic('/effort_controller/commands', 'std_msgs/msg/Float64MultiArray')
        for ns, topic, msg in msgs:
            writer.write_message(topic, ns, msg)
    return path
