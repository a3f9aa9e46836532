"""The paper's closed forms for the two-link PUMA-560 model (section V.A), for the tests only."""

import numpy as np

H0, H1, H2 = 2.082, 0.373, 0.336
G1, G2 = 37.19, 8.47
IM1, IM2 = 4.71, 0.83
F1, F2 = 27.6, 4.54
F = np.diag([F1, F2])


def H(q):
    c2 = np.cos(q[1])
    return np.array([[IM1 + H0 + 2 * H1 * c2, H2 + H1 * c2],
                     [H2 + H1 * c2, IM2 + H2]])


def C(q, v):
    return H1 * np.sin(q[1]) * np.array([[-v[1], -(v[0] + v[1])],
                                         [v[0], 0.0]])


def g(q):
    return np.array([G1 * np.cos(q[0]) + G2 * np.cos(q[0] + q[1]),
                     G2 * np.cos(q[0] + q[1])])


def psi(q, x, tau):
    return np.linalg.solve(H(q), tau - C(q, x) @ x - F @ x - g(q))
