"""The passivity-based dynamic controllers (paper (32) and (38)), one formula.

Both are

    tau = B*^-1 { Q* zeta_r dot + C* zeta_r + D* - (K + C_K) E },  E = zeta - zeta_r,

with zeta_r = (eta_r, -J^T e_p) for (nh,h) (32) and (eta_r, u_r) for (nh,nh)
(38); all model terms are evaluated with the controller's *nominal*
parameters at the measured (q, zeta). In closed loop with an exact model this
gives Q* Edot = -(K + C* + C_K) E (paper (33)).
"""

from __future__ import annotations

from .. import linalg
from ..models.lagrange import Reduced


def computed_torque(red: Reduced, zeta, zeta_r, zeta_r_dot, K_diag, use_correction: bool = True):
    """tau, shape (n_tau,). ``K_diag`` (m,) is the diagonal of K."""
    E = zeta - zeta_r
    damping = K_diag * E + (red.CK @ E if use_correction else 0.0)
    rhs = red.Qs @ zeta_r_dot + red.Cs @ zeta_r + red.Ds - damping
    return linalg.solve(red.Bs, rhs)
