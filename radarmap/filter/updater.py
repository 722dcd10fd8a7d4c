"""The EK-PHD update step (eq. 8) with ellipsoidal gating and clutter.

The all-pairs part (:func:`pair_likelihoods`) is the hot loop; ``radarmap.kernels`` runs the
same computation as a Warp kernel for many UEs at once.
"""

from dataclasses import dataclass

import numpy as np

from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import RangeBearingModel, wrap_angle


@dataclass(frozen=True)
class ComponentTerms:
    """Per-component EKF terms (Sec. III-C), computed once per predicted component i.

    S_i = H_i P_i H_i^T + Sigma, K_i = P_i H_i^T S_i^-1, P_i|k = P_i - K_i S_i K_i^T.
    """

    predicted_z: np.ndarray  # (J, 2) h(m_i)
    jacobian: np.ndarray  # (J, 2, 2) H_i
    innovation_cov: np.ndarray  # (J, 2, 2) S_i
    innovation_cov_inv: np.ndarray  # (J, 2, 2) S_i^-1
    log_normaliser: np.ndarray  # (J,) -log(2 pi sqrt(det S_i))
    gain: np.ndarray  # (J, 2, 2) K_i
    posterior_cov: np.ndarray  # (J, 2, 2) P_i|k


@dataclass(frozen=True)
class PairLikelihoods:
    """The all-pairs likelihood and gating matrix: component i (rows) x detection j (columns)."""

    innovation: np.ndarray  # (J, M, 2) wrapped z_j - h(m_i)
    mahalanobis2: np.ndarray  # (J, M) nu^T S_i^-1 nu
    in_gate: np.ndarray  # (J, M) bool, mahalanobis2 <= T_G
    likelihood: np.ndarray  # (J, M) N(z_j; h(m_i), S_i)


def component_terms(
    means: np.ndarray, covs: np.ndarray, ue_xy: np.ndarray, noise_cov: np.ndarray
) -> ComponentTerms:
    """The per-component part of the update, for every predicted component."""
    h, H = RangeBearingModel.predict(means, ue_xy)
    PHt = covs @ np.swapaxes(H, 1, 2)
    S = H @ PHt + noise_cov
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    S_inv = np.empty_like(S)
    S_inv[:, 0, 0] = S[:, 1, 1] / det
    S_inv[:, 1, 1] = S[:, 0, 0] / det
    S_inv[:, 0, 1] = -S[:, 0, 1] / det
    S_inv[:, 1, 0] = -S[:, 1, 0] / det
    K = PHt @ S_inv
    P_post = covs - K @ S @ np.swapaxes(K, 1, 2)
    P_post = 0.5 * (P_post + np.swapaxes(P_post, 1, 2))
    return ComponentTerms(
        predicted_z=h,
        jacobian=H,
        innovation_cov=S,
        innovation_cov_inv=S_inv,
        log_normaliser=-np.log(2.0 * np.pi * np.sqrt(det)),
        gain=K,
        posterior_cov=P_post,
    )


def pair_likelihoods(
    terms: ComponentTerms, detections: np.ndarray, gate_threshold: float
) -> PairLikelihoods:
    """Innovation, squared Mahalanobis distance, gate flag and likelihood of every (i, j).

    d_ij = nu_ij^T S_i^-1 nu_ij (NOTES 2: S^-1, not S), gated when d_ij <= T_G, and
    N(z_j; h(m_i), S_i) = exp(-d_ij / 2) / (2 pi sqrt(det S_i)).
    """
    nu = detections[None, :, :] - terms.predicted_z[:, None, :]
    nu[..., 1] = wrap_angle(nu[..., 1])
    Si = terms.innovation_cov_inv
    d2 = (
        Si[:, None, 0, 0] * nu[..., 0] ** 2
        + (Si[:, None, 0, 1] + Si[:, None, 1, 0]) * nu[..., 0] * nu[..., 1]
        + Si[:, None, 1, 1] * nu[..., 1] ** 2
    )
    likelihood = np.exp(terms.log_normaliser[:, None] - 0.5 * d2)
    return PairLikelihoods(
        innovation=nu, mahalanobis2=d2, in_gate=d2 <= gate_threshold, likelihood=likelihood
    )


@dataclass(frozen=True)
class UpdateResult:
    """The posterior mixture and, per detection, whether any component gated it."""

    posterior: GaussianMixture
    gated: np.ndarray  # (M,) bool


class PhdUpdater:
    """v_k = (1 - P_D) v_k|k-1 + sum_z sum_i w_i(z) N(x; m_i|k(z), P_i|k) (eq. 8).

    w_i(z) = P_D w_i q_i(z) / (lambda_c + P_D sum_l w_l q_l(z)), where q_i(z) is the
    likelihood N(z; h(m_i), S_i) of a gated pair and 0 outside the gate: gating restricts both
    the updated components and the normalising sum to the pairs inside the gate.
    """

    def __init__(
        self,
        noise_cov: np.ndarray,
        detection_probability: float,
        clutter_intensity: float,
        gate_threshold: float,
    ) -> None:
        self.noise_cov = np.asarray(noise_cov, dtype=np.float64)
        self.detection_probability = detection_probability
        self.clutter_intensity = clutter_intensity
        self.gate_threshold = gate_threshold

    def update(
        self, predicted: GaussianMixture, ue_xy: np.ndarray, detections: np.ndarray
    ) -> UpdateResult:
        """The posterior after the detections (M, 2) [range_m, azimuth_rad] at ``ue_xy``."""
        missed = GaussianMixture(
            weights=(1.0 - self.detection_probability) * predicted.weights,
            means=predicted.means,
            covs=predicted.covs,
            types=predicted.types,
            birth_ids=predicted.birth_ids,
        )
        n_detections = len(detections)
        if len(predicted) == 0 or n_detections == 0:
            return UpdateResult(missed, np.zeros(n_detections, dtype=bool))
        terms = component_terms(predicted.means, predicted.covs, ue_xy, self.noise_cov)
        pairs = pair_likelihoods(terms, detections, self.gate_threshold)
        numerator = np.where(
            pairs.in_gate,
            self.detection_probability * predicted.weights[:, None] * pairs.likelihood,
            0.0,
        )
        weights = numerator / (self.clutter_intensity + numerator.sum(axis=0))
        comp, det = np.nonzero(pairs.in_gate)
        gain, nu = terms.gain[comp], pairs.innovation[comp, det]
        detected = GaussianMixture(
            weights=weights[comp, det],
            means=predicted.means[comp] + (gain @ nu[:, :, None])[:, :, 0],
            covs=terms.posterior_cov[comp],
            types=predicted.types[comp],
            birth_ids=predicted.birth_ids[comp],
        )
        return UpdateResult(
            GaussianMixture.concatenate([missed, detected]), pairs.in_gate.any(axis=0)
        )
