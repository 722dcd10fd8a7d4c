"""Measurement and transition models of the EK-PHD filter (Sec. III-B and III-C).

All functions are vectorised over a leading component axis: ``means`` is (J, 2), ``covs`` is
(J, 2, 2), and a UE position is (2,) or one row per component (J, 2) (many UEs at once).
"""

import numpy as np

_MIN_RANGE_M = 1e-6  # keeps h and its Jacobian finite for a landmark on top of the UE


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles into (-pi, pi] (NOTES 1: every azimuth innovation is wrapped)."""
    wrapped = np.mod(angle_rad + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


class RangeBearingModel:
    """z = h(m) + n, n ~ N(0, Sigma): range and azimuth of a landmark seen from the UE.

    h(m) = [sqrt(dx^2 + dy^2), atan2(dy, dx)] with [dx, dy] = m - ue, and the Jacobian
    H = [[dx/r, dy/r], [-dy/r^2, dx/r^2]] (Sec. III-C, with atan2 for the full circle).
    """

    def __init__(self, noise_cov: np.ndarray) -> None:
        self.noise_cov = np.asarray(noise_cov, dtype=np.float64)

    @staticmethod
    def predict(means: np.ndarray, ue_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(m) (J, 2) and H(m) (J, 2, 2) for every component."""
        d = means - ue_xy
        r2 = np.maximum(np.einsum("ji,ji->j", d, d), _MIN_RANGE_M**2)
        r = np.sqrt(r2)
        h = np.stack([r, np.arctan2(d[:, 1], d[:, 0])], axis=1)
        H = np.empty((len(means), 2, 2))
        H[:, 0, 0] = d[:, 0] / r
        H[:, 0, 1] = d[:, 1] / r
        H[:, 1, 0] = -d[:, 1] / r2
        H[:, 1, 1] = d[:, 0] / r2
        return h, H

    @staticmethod
    def to_position(detections: np.ndarray, ue_xy: np.ndarray) -> np.ndarray:
        """The inverse of h: ue + d [cos theta, sin theta] for each detection (M, 2)."""
        rng, az = detections[:, 0], detections[:, 1]
        return ue_xy + np.stack([rng * np.cos(az), rng * np.sin(az)], axis=1)

    def birth_covariance(self, detections: np.ndarray) -> np.ndarray:
        """(H^T Sigma^-1 H)^-1 = G Sigma G^T at the birth mean (NOTES 5).

        G = dm/dz = [[cos theta, -d sin theta], [sin theta, d cos theta]] is the inverse of H at
        m = ue + d [cos theta, sin theta], so no matrix inverse is needed.
        """
        rng, az = detections[:, 0], detections[:, 1]
        c, s = np.cos(az), np.sin(az)
        G = np.empty((len(detections), 2, 2))
        G[:, 0, 0] = c
        G[:, 0, 1] = -rng * s
        G[:, 1, 0] = s
        G[:, 1, 1] = rng * c
        return G @ self.noise_cov @ np.swapaxes(G, 1, 2)


class ScattererTransition:
    """A point scatterer is static: m_k|k-1 = m_k-1, P_k|k-1 = P_k-1 (Sec. III-B)."""

    @staticmethod
    def predict(
        means: np.ndarray, covs: np.ndarray, ue_prev_xy: np.ndarray, ue_xy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted means and covariances (unchanged copies)."""
        return means.copy(), covs.copy()


class ReflectorTransition:
    """The incidence point on a wall slides along the wall as the UE moves (Sec. III-B, Fig. 1).

    With theta = atan2(dy, dx) from the previous UE position to m, the wall direction is
    u(m) = A [cos theta, sin theta] = [-sin theta, cos theta] (A: 90 degree rotation), and the
    UE motion v = ue_k - ue_k-1 moves the point by its projection onto the wall:

        f(m) = m + t u(m),  t = v^T u(m).

    Since d theta / dm = u^T / r, du/dm = -u_check u^T / r with u_check = [cos, sin]. The exact
    Jacobian (NOTES 4) is

        F = I + t du/dm + u v^T du/dm = I - (t / r) u_check u^T - ((v^T u_check) / r) u u^T,

    and the paper's form, which treats t as a constant, is F = I - (t / r) u_check u^T.
    """

    def __init__(self, jacobian: str = "exact") -> None:
        if jacobian not in ("exact", "paper"):
            raise ValueError(f"jacobian: must be 'exact' or 'paper', got {jacobian!r}")
        self.jacobian = jacobian

    def function_and_jacobian(
        self, means: np.ndarray, ue_prev_xy: np.ndarray, ue_xy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """f(m) (J, 2) and F(m) (J, 2, 2)."""
        d = means - ue_prev_xy
        r = np.maximum(np.hypot(d[:, 0], d[:, 1]), _MIN_RANGE_M)
        u_check = d / r[:, None]
        u = np.stack([-u_check[:, 1], u_check[:, 0]], axis=1)
        v = np.asarray(ue_xy, dtype=np.float64) - ue_prev_xy  # (2,) or (J, 2)
        t = u[:, 0] * v[..., 0] + u[:, 1] * v[..., 1]
        predicted = means + t[:, None] * u
        F = np.eye(2) - (t / r)[:, None, None] * (u_check[:, :, None] * u[:, None, :])
        if self.jacobian == "exact":
            along_normal = u_check[:, 0] * v[..., 0] + u_check[:, 1] * v[..., 1]
            F = F - (along_normal / r)[:, None, None] * (u[:, :, None] * u[:, None, :])
        return predicted, F

    def predict(
        self, means: np.ndarray, covs: np.ndarray, ue_prev_xy: np.ndarray, ue_xy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """m_k|k-1 = f(m), P_k|k-1 = F P F^T."""
        predicted, F = self.function_and_jacobian(means, ue_prev_xy, ue_xy)
        return predicted, F @ covs @ np.swapaxes(F, 1, 2)
