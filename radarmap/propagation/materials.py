"""Wall materials: ITU-R P.2040-3 permittivity model and the TE reflection coefficient.

For a building material, ITU-R P.2040-3 (Table 3) models the relative permittivity and the
conductivity as power laws of the frequency ``f`` in GHz::

    eps_r' = a f^b,        sigma = c f^d   [S/m]

and the complex relative permittivity is ``eta = eps_r' - j sigma / (2 pi f eps_0)``
(``= eps_r' - j 17.98 sigma / f_GHz``). For vertical walls and horizontal rays a vertically
polarised wave is TE (electric field normal to the plane of incidence). At the incidence angle
``theta`` (from the wall normal) the half-space Fresnel coefficient is::

    R_TE = (cos theta - sqrt(eta - sin^2 theta)) / (cos theta + sqrt(eta - sin^2 theta))

and a slab of thickness ``t`` (P.2040-3 eq. 37, multiple internal reflections) reflects::

    Gamma = R_TE (1 - e^{-j 2 q}) / (1 - R_TE^2 e^{-j 2 q}),
    q = (2 pi t / lambda) sqrt(eta - sin^2 theta)

radarmap uses the slab form with the thicknesses of :data:`MATERIALS` (concrete 0.2 m, as in
the Sionna fixture: ``|Gamma| = 0.393`` at normal incidence and 30 GHz). ``metal`` is a perfect
reflector, ``Gamma = -1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["MATERIALS", "Material", "reflection_coefficient"]

EPS0 = 8.8541878128e-12
"""Vacuum permittivity in F/m."""
C0 = 299_792_458.0
"""Speed of light in m/s."""


@dataclass(frozen=True)
class Material:
    """ITU-R P.2040-3 coefficients ``a, b, c, d`` (f in GHz) and the slab thickness in m.

    ``thickness_m = inf`` is a half-space; ``perfect`` marks a perfect conductor.
    """

    a: float
    b: float
    c: float
    d: float
    thickness_m: float
    perfect: bool = False

    def permittivity(self, freq_hz: float) -> complex:
        """Complex relative permittivity ``eta = a f^b - j c f^d / (2 pi f eps_0)``."""
        f_ghz = freq_hz / 1e9
        sigma = self.c * f_ghz**self.d
        return complex(self.a * f_ghz**self.b, -sigma / (2.0 * np.pi * freq_hz * EPS0))


MATERIALS: dict[str, Material] = {
    "concrete": Material(5.24, 0.0, 0.0462, 0.7822, 0.2),
    "brick": Material(3.91, 0.0, 0.0238, 0.16, 0.1),
    "plasterboard": Material(2.73, 0.0, 0.0085, 0.9395, 0.0125),
    "wood": Material(1.99, 0.0, 0.0047, 1.0718, 0.03),
    "glass": Material(6.31, 0.0, 0.0036, 1.3394, 0.01),
    "ceilingboard": Material(1.48, 0.0, 0.0011, 1.0750, 0.01),
    "chipboard": Material(2.58, 0.0, 0.0217, 0.7800, 0.02),
    "floorboard": Material(3.66, 0.0, 0.0044, 1.3515, 0.02),
    "metal": Material(1.0, 0.0, 1e7, 0.0, np.inf, perfect=True),
}
"""ITU-R P.2040-3 Table 3 materials (valid 1-100 GHz; brick 1-40 GHz) with typical thicknesses."""


def reflection_coefficient(material: str, freq_hz: float, cos_theta: ArrayLike) -> np.ndarray:
    """The TE slab reflection coefficient ``Gamma`` (complex) at ``cos(theta)`` of incidence.

    Raises ``ValueError`` for a material not in :data:`MATERIALS`.
    """
    if material not in MATERIALS:
        raise ValueError(f"material: unknown {material!r} (known: {', '.join(MATERIALS)})")
    mat = MATERIALS[material]
    cos_t = np.clip(np.abs(np.asarray(cos_theta, dtype=np.float64)), 0.0, 1.0)
    if mat.perfect:
        return np.full(cos_t.shape, -1.0 + 0.0j)
    eta = mat.permittivity(freq_hz)
    root = np.sqrt(eta - (1.0 - cos_t**2) + 0.0j)
    r = (cos_t - root) / (cos_t + root)
    if not np.isfinite(mat.thickness_m):
        return r
    q = 2.0 * np.pi * freq_hz / C0 * mat.thickness_m * root
    # Im(q) < 0 for a lossy slab, so e^{-j2q} decays with the thickness.
    phase = np.exp(-2j * q)
    return r * (1.0 - phase) / (1.0 - r**2 * phase)
