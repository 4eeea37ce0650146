"""Constant-velocity 3D Kalman filter, vectorised over tracks (numpy, float64).

State ``[x, y, z, θ, l, w, h, vx, vy, vz]`` in the tracker's world frame (the paper's Z; ImmortalTracker's order),
measurement ``[x, y, z, θ, l, w, h]``. Boxes elsewhere in m3det are ``[x, y, z, l, w, h, yaw]``:
:func:`boxes_to_measurements` and :func:`states_to_boxes` convert.

Time is in seconds. A track's Δt is measured from its **last update** to the frame being predicted, so one
predict spans the whole gap of missed frames (and clip gaps) at once; an unmatched track's filter is never
touched (its box is the prediction). Q and R are constant per update, as in ImmortalTracker (Q is not scaled by
Δt); P0 = diag(initial_box_variance × 7, initial_velocity_variance × 3) with the velocity starting at 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m3det.geometry.boxes import wrap_angle

__all__ = [
    "STATE_DIM",
    "MEAS_DIM",
    "KalmanState",
    "ConstantVelocityKF",
    "boxes_to_measurements",
    "states_to_boxes",
    "correct_track_yaw",
]

STATE_DIM = 10
MEAS_DIM = 7
YAW = 3  # index of θ in the state and the measurement
_VEL = slice(7, 10)
_POS = slice(0, 3)
# measurement order [x, y, z, θ, l, w, h] taken from box order [x, y, z, l, w, h, yaw], and back
_BOX_TO_MEAS = [0, 1, 2, 6, 3, 4, 5]
_MEAS_TO_BOX = [0, 1, 2, 4, 5, 6, 3]


def boxes_to_measurements(boxes: np.ndarray) -> np.ndarray:
    """``[N, 7]`` boxes ``[x, y, z, l, w, h, yaw]`` -> ``[N, 7]`` measurements ``[x, y, z, θ, l, w, h]``, θ wrapped."""
    z = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[:, _BOX_TO_MEAS].copy()
    z[:, YAW] = wrap_angle(z[:, YAW])
    return z


def states_to_boxes(states: np.ndarray) -> np.ndarray:
    """``[N, 10]`` states (or ``[N, 7]`` measurements) -> ``[N, 7]`` boxes ``[x, y, z, l, w, h, yaw]``, yaw wrapped."""
    s = np.asarray(states, dtype=np.float64)
    out = s.reshape(-1, s.shape[-1])[:, :MEAS_DIM][:, _MEAS_TO_BOX].copy()
    out[:, 6] = wrap_angle(out[:, 6])
    return out


def correct_track_yaw(theta_track: np.ndarray, theta_det: np.ndarray) -> np.ndarray:
    """The track yaw to update from, given the detection's (both ``[N]``, wrapped to [-π, π)).

    1. An obtuse difference (π/2 < |Δ| < 3π/2) means the heading flipped: the **track** turns by π (re-wrapped);
       the detection is left alone and velocities are not touched.
    2. A remaining |Δ| ≥ 3π/2 straddles ±π: the track moves by ±2π towards the detection so the update takes the
       short way; the result may lie outside [-π, π) and is wrapped after the update.
    """
    trk = wrap_angle(np.asarray(theta_track, dtype=np.float64))
    det = wrap_angle(np.asarray(theta_det, dtype=np.float64))
    trk = np.atleast_1d(trk).copy()
    det = np.atleast_1d(det)
    d = np.abs(det - trk)
    flip = (d > np.pi / 2) & (d < 3 * np.pi / 2)
    trk[flip] = wrap_angle(trk[flip] + np.pi)
    far = np.abs(det - trk) >= 3 * np.pi / 2
    trk[far] += np.where(det[far] > 0, 2 * np.pi, -2 * np.pi)
    return trk


@dataclass
class KalmanState:
    """The filters of T tracks.

    Attributes:
        x: ``[T, 10]`` posterior means.
        P: ``[T, 10, 10]`` posterior covariances.
        t_update: ``[T]`` time (s) of each track's last update (its birth for a new track).
    """

    x: np.ndarray
    P: np.ndarray
    t_update: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    @classmethod
    def empty(cls) -> "KalmanState":
        return cls(np.zeros((0, STATE_DIM)), np.zeros((0, STATE_DIM, STATE_DIM)), np.zeros(0))

    def select(self, index: np.ndarray) -> "KalmanState":
        idx = np.asarray(index)
        return KalmanState(self.x[idx].copy(), self.P[idx].copy(), self.t_update[idx].copy())

    def concat(self, other: "KalmanState") -> "KalmanState":
        return KalmanState(
            np.concatenate([self.x, other.x]), np.concatenate([self.P, other.P]),
            np.concatenate([self.t_update, other.t_update]),
        )


class ConstantVelocityKF:
    """The filter's constant matrices and its three operations; states are passed in and returned.

    Args:
        process_noise: q of Q = q·I10.
        measurement_noise: r of R = r·I7.
        initial_box_variance, initial_velocity_variance: the P0 diagonal.
    """

    def __init__(self, process_noise: float = 1.0, measurement_noise: float = 1.0,
                 initial_box_variance: float = 10.0, initial_velocity_variance: float = 10000.0):
        self.Q = np.eye(STATE_DIM) * process_noise
        self.R = np.eye(MEAS_DIM) * measurement_noise
        self.P0 = np.diag([initial_box_variance] * MEAS_DIM + [initial_velocity_variance] * 3)
        self.H = np.zeros((MEAS_DIM, STATE_DIM))
        self.H[:, :MEAS_DIM] = np.eye(MEAS_DIM)

    @classmethod
    def from_config(cls, cfg) -> "ConstantVelocityKF":
        """From a :class:`~m3det.config.TrackingConfig`."""
        return cls(cfg.process_noise, cfg.measurement_noise, cfg.initial_box_variance, cfg.initial_velocity_variance)

    # ------------------------------------------------------------------------------------------ operations
    def initiate(self, boxes: np.ndarray, time: float | np.ndarray) -> KalmanState:
        """New filters at ``[N, 7]`` boxes with zero velocity, born at ``time`` (s)."""
        z = boxes_to_measurements(boxes)
        n = len(z)
        x = np.zeros((n, STATE_DIM))
        x[:, :MEAS_DIM] = z
        P = np.broadcast_to(self.P0, (n, STATE_DIM, STATE_DIM)).copy()
        return KalmanState(x, P, np.broadcast_to(np.asarray(time, dtype=np.float64), (n,)).copy())

    def _transition(self, dt: np.ndarray) -> np.ndarray:
        """``[T, 10, 10]`` F(Δt)."""
        F = np.broadcast_to(np.eye(STATE_DIM), (len(dt), STATE_DIM, STATE_DIM)).copy()
        F[:, _POS, _VEL] = np.eye(3)[None] * dt[:, None, None]
        return F

    def _gaps(self, state: KalmanState, time: float | np.ndarray) -> np.ndarray:
        dt = np.broadcast_to(np.asarray(time, dtype=np.float64), state.t_update.shape) - state.t_update
        if np.any(dt < 0):
            raise ValueError(f"time runs backwards: a track was last updated {-dt.min():.3f} s after the frame")
        return dt

    def predict(self, state: KalmanState, time: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prior at ``time`` for every track, without changing ``state``: (``[T, 10]`` means, ``[T, 10, 10]``).

        Δt = time − t_update per track; the yaw is wrapped. This is what association and coasting use.
        """
        dt = self._gaps(state, time)
        F = self._transition(dt)
        P = F @ state.P @ np.swapaxes(F, 1, 2) + self.Q
        return self._predict_mean(state, dt), P

    def predict_mean(self, state: KalmanState, time: float | np.ndarray) -> np.ndarray:
        """``[T, 10]`` prior means at ``time`` (:meth:`predict` without the covariances: what association reads)."""
        return self._predict_mean(state, self._gaps(state, time))

    @staticmethod
    def _predict_mean(state: KalmanState, dt: np.ndarray) -> np.ndarray:
        x = state.x.copy()
        x[:, _POS] += state.x[:, _VEL] * dt[:, None]  # F(dt) x: the positions move by their velocities
        x[:, YAW] = wrap_angle(x[:, YAW])
        return x

    def update(self, state: KalmanState, boxes: np.ndarray, time: float | np.ndarray) -> KalmanState:
        """Posterior of every track of ``state`` given its matched ``[T, 7]`` box at ``time``; a new state.

        One predict over the gap since the last update, then the yaw correction of :func:`correct_track_yaw`,
        then the Kalman update with the Joseph-form covariance, then yaw wrapping.
        """
        z = boxes_to_measurements(boxes)
        if len(z) != len(state):
            raise ValueError(f"{len(z)} boxes for {len(state)} tracks")
        x, P = self.predict(state, time)
        x[:, YAW] = correct_track_yaw(x[:, YAW], z[:, YAW])
        H, R = self.H, self.R
        S = H @ P @ H.T + R  # [T, 7, 7]
        PHt = P @ H.T  # [T, 10, 7]
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, 1, 2)), 1, 2)  # P Hᵀ S⁻¹ (S symmetric)
        y = z - x[:, :MEAS_DIM]
        x = x + np.einsum("tij,tj->ti", K, y)
        x[:, YAW] = wrap_angle(x[:, YAW])
        I_KH = np.eye(STATE_DIM) - K @ H
        P = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
        t = np.broadcast_to(np.asarray(time, dtype=np.float64), (len(x),)).copy()
        return KalmanState(x, P, t)

    def gain(self, state: KalmanState, time: float | np.ndarray) -> np.ndarray:
        """``[T, 10, 7]`` Kalman gain an update at ``time`` would use (for inspection and tests)."""
        _, P = self.predict(state, time)
        S = self.H @ P @ self.H.T + self.R
        return np.swapaxes(np.linalg.solve(S, np.swapaxes(P @ self.H.T, 1, 2)), 1, 2)
