"""A constant-velocity Kalman filter over many tracks at once, in the plane.

State per track ``[x, y, vx, vy]`` (m, m/s) in the odometry frame; the measurement is the
position (``H = [I 0]``). The process noise is white acceleration (``q``, m^2/s^3, the
"nearly constant velocity" model of Bar-Shalom): people walk at nearly constant velocity
over a scan period and turn over seconds. Every function takes and returns stacked arrays
for all tracks and writes out the block structure of F and H instead of multiplying 4x4
matrices, so a scan costs a few dozen small numpy calls whatever the crowd (a Python loop
over tracks, as filterpy's one-object ``KalmanFilter`` needs, costs tens of microseconds
per track and scan).
"""

from __future__ import annotations

import numpy as np

STATE_DIM = 4


def process_noise(dt: float, q: float) -> np.ndarray:
    """Q (4, 4) of white acceleration with spectral density ``q`` over ``dt`` seconds."""
    a, b, c = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    return np.array(
        [[a, 0.0, b, 0.0], [0.0, a, 0.0, b], [b, 0.0, c, 0.0], [0.0, b, 0.0, c]],
    )


def predict(x: np.ndarray, p: np.ndarray, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """States (T, 4) and covariances (T, 4, 4) ``dt`` seconds later: x' = F x, P' = F P F^T + Q
    with F = [[I, dt I], [0, I]]."""
    x_new = x.copy()
    x_new[:, :2] += dt * x[:, 2:]
    p_new = p.copy()
    p_new[:, :2, :] += dt * p[:, 2:, :]  # F P
    p_new[:, :, :2] += dt * p_new[:, :, 2:]  # (F P) F^T
    p_new += process_noise(dt, q)
    return x_new, p_new


def innovation_inverse(p: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverses (T, 2, 2) and determinants (T,) of S = H P H^T + R, the spread of where each
    track's detection should be, in closed form (2x2: np.linalg.inv's call overhead would
    dominate)."""
    a, b, d = p[:, 0, 0] + r * r, p[:, 0, 1], p[:, 1, 1] + r * r
    det = a * d - b * b  # (T,)
    inv = np.empty((len(p), 2, 2))
    inv[:, 0, 0], inv[:, 1, 1] = d / det, a / det
    inv[:, 0, 1] = inv[:, 1, 0] = -b / det
    return inv, det


def residuals(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (T, D) along x and along y of detections z (D, 2) from tracks x (T, 4)."""
    return z[None, :, 0] - x[:, 0, None], z[None, :, 1] - x[:, 1, None]


def mahalanobis_sq(dx: np.ndarray, dy: np.ndarray, s_inv: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances (T, D) of residuals (T, D), (T, D) under the tracks'
    innovation inverses (T, 2, 2)."""
    a, b, d = s_inv[:, 0, 0, None], s_inv[:, 0, 1, None], s_inv[:, 1, 1, None]
    return a * dx * dx + 2.0 * b * dx * dy + d * dy * dy


def update(
    x: np.ndarray, p: np.ndarray, s_inv: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """States (M, 4) and covariances (M, 4, 4) of M tracks after each took its detection
    z (M, 2), given their innovation inverses (M, 2, 2): K = P H^T S^-1, P' = P - K H P
    (symmetrised: rounding must not make it lopsided over thousands of scans)."""
    k = p[:, :, :2] @ s_inv  # (M, 4, 2)
    y = z - x[:, :2]  # (M, 2)
    x_new = x + (k @ y[:, :, None])[:, :, 0]  # (M, 4)
    p_new = p - k @ p[:, :2, :]  # (M, 4, 4)
    return x_new, 0.5 * (p_new + np.swapaxes(p_new, 1, 2))


def initial_state(z: np.ndarray, r: float, velocity_std: float) -> tuple[np.ndarray, np.ndarray]:
    """States (B, 4) and covariances (B, 4, 4) of tracks born at detections z (B, 2):
    at rest, with the velocity as uncertain as a walking person's."""
    x = np.concatenate([z, np.zeros_like(z)], axis=1)  # (B, 4)
    p = np.zeros((len(z), STATE_DIM, STATE_DIM))
    p[:, 0, 0] = p[:, 1, 1] = r * r
    p[:, 2, 2] = p[:, 3, 3] = velocity_std * velocity_std
    return x, p
