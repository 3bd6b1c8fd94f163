"""The paper's sufficient gain conditions: one table per system, read by every study and report.

Theorem 1 ((nh,h), paper section 5): k3 > 1/2 and K1 > 1/2. Theorem 2 ((nh,nh),
section 6): in addition Lambda > I/2 and K2 > Kmax^2/2 with Kmax = sup ||K_l||
(spectral norm) over the motion. K1 and K2 act on the velocity loop, so they
matter only in dynamic mode; kinematic (ideal) mode keeps k3 and Lambda.
Conditions are *sufficient*: violating one does not mean instability (the
condition studies measure how conservative each is).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np


def _half(kmax: float | None = None) -> float:
    return 0.5


def _half_kmax_squared(kmax: float | None = None) -> float:
    return math.nan if kmax is None or not math.isfinite(kmax) else 0.5 * kmax**2


def slowest_root_rate(a, b):
    """Slowest decay rate min(-Re r) over the roots r of r^2 + a r + b = 0 (elementwise; a, b arrays).

    Real roots (a^2 >= 4 b): (a - sqrt(a^2 - 4 b)) / 2, computed as 2 b / (a + sqrt(a^2 - 4 b)) so that a
    small b (a slow root next to a fast one) keeps its digits; complex roots: a / 2. Zero or negative where
    the polynomial is not Hurwitz (b <= 0 or a <= 0).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    disc = a * a - 4.0 * b
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        real = np.where(a + sq > 0, 2.0 * b / np.where(a + sq > 0, a + sq, 1.0), 0.5 * (a - sq))
    return np.where(disc >= 0, real, 0.5 * a)


def _platform_rate(gains) -> float:
    # Samson's loop linearised about a straight path (c = 0): l'' + k3 l' + k2 v^2 l = 0 (docs/model.md)
    return float(slowest_root_rate(_scalar(gains.k3), _scalar(gains.k2) * _scalar(gains.v) ** 2))


def _arm_rate(gains) -> float:
    # the ideal (nh,nh) arm loop xi_m dot = -Lambda xi_m (29): its slowest rate is Lambda's smallest eigenvalue
    lam = np.asarray(gains.Lambda, dtype=float)
    return float(np.linalg.eigvalsh(lam).min()) if lam.ndim == 2 else float(lam)


def _scalar(v) -> float:
    return float(np.asarray(v, dtype=float))


PLATFORM_RATE_TEXT = "the slow root of Samson's linearised loop r^2 + k3 r + k2 v^2 = 0"
ARM_RATE_TEXT = "the smallest eigenvalue of Lambda (xi_m dot = -Lambda xi_m)"


@dataclasses.dataclass(frozen=True)
class Condition:
    """One sufficient condition ``gain > bound(Kmax)`` (for the matrix Lambda: its smallest eigenvalue).

    ``key``: the gain's name; ``text``: how the paper states it; ``theorem``; ``subsystem``: the index
    into :data:`jaxmm.summaries.SUBSYSTEMS` whose convergence it governs; ``modes``: where it applies;
    ``needs_kmax``: the bound depends on Kmax; ``rate(gains)``: the slowest theoretical decay rate (1/s)
    of the loop the condition governs, in its ideal (kinematic) form, described by ``rate_text``; the
    condition studies choose their horizon from it.
    """

    key: str
    text: str
    theorem: str
    subsystem: int
    modes: tuple[str, ...]
    bound: Callable[[float | None], float]
    needs_kmax: bool = False
    rate: Callable[[object], float] = _platform_rate
    rate_text: str = PLATFORM_RATE_TEXT

    def scalar(self, gains) -> float:
        """The gain's value compared with the bound (Lambda: its smallest eigenvalue)."""
        v = np.asarray(getattr(gains, self.key), dtype=float)
        return float(np.linalg.eigvalsh(v).min()) if v.ndim == 2 else float(v)

    def holds(self, gains, kmax: float | None = None) -> bool | None:
        """Whether ``gains`` satisfy it (None: the bound is unknown, e.g. no Kmax)."""
        b = self.bound(kmax)
        return None if not math.isfinite(b) else self.scalar(gains) > b


_K3 = dict(key="k3", text="k3 > 1/2", subsystem=0, modes=("dynamic", "kinematic"), bound=_half)
_K1 = dict(key="K1", text="K1 > 1/2", subsystem=0, modes=("dynamic",), bound=_half)
CONDITIONS: dict[str, dict[str, Condition]] = {
    "nhh": {c.key: c for c in (Condition(theorem="Theorem 1", **_K3), Condition(theorem="Theorem 1", **_K1))},
    "nhnh": {
        c.key: c
        for c in (
            Condition(theorem="Theorem 2", **_K3),
            Condition(theorem="Theorem 2", **_K1),
            Condition(
                key="Lambda",
                text="Lambda > I/2",
                theorem="Theorem 2",
                subsystem=1,
                modes=("dynamic", "kinematic"),
                bound=_half,
                rate=_arm_rate,
                rate_text=ARM_RATE_TEXT,
            ),  # fmt: skip
            Condition(
                key="K2",
                text="K2 > Kmax^2/2",
                theorem="Theorem 2",
                subsystem=1,
                modes=("dynamic",),
                bound=_half_kmax_squared,
                needs_kmax=True,
                rate=_arm_rate,
                rate_text=ARM_RATE_TEXT,
            ),  # fmt: skip
        )
    },
}
THEOREMS = {"nhh": "Theorem 1", "nhnh": "Theorem 2"}
# Gain keys that address one entry of a condition's gain (a diagonal entry of Lambda).
ENTRY_OF = {"Lambda_1": "Lambda", "Lambda_2": "Lambda"}


def conditions(system: str, mode: str | None = None) -> dict[str, Condition]:
    """The conditions of ``system`` ("nhh" or "nhnh"), those that apply in ``mode`` if given."""
    table = CONDITIONS[system]
    return {k: c for k, c in table.items() if mode is None or mode in c.modes}


def condition_for(system: str, gain: str) -> Condition | None:
    """The condition on gain name ``gain`` (``Lambda_1`` -> Lambda's), or None."""
    return CONDITIONS.get(system, {}).get(ENTRY_OF.get(gain, gain))


def violated(system: str, mode: str, gains, kmax: float | None = None) -> list[str]:
    """The texts of the conditions ``gains`` violate in ``mode`` (K2 against ``kmax``; skipped if unknown)."""
    out = []
    for c in conditions(system, mode).values():
        ok = c.holds(gains, kmax)
        if ok is False:
            out.append(c.text if not c.needs_kmax else f"{c.text} (Kmax^2/2 = {c.bound(kmax):.4g})")
    return out


def violation_bits(system: str, mode: str, gains, kmax) -> np.ndarray:
    """Per rollout, a bitmask of the conditions violated: bit i for the i-th condition of
    ``conditions(system)`` (table order; one that does not apply in ``mode`` is never set).

    ``gains``: a gains pytree whose leaves carry a leading batch axis (B,); ``kmax`` (B,): each run's own
    sup ||K_l|| along its motion (NaN: unknown, then K2 is not judged).
    """
    kmax = np.asarray(kmax, dtype=float).reshape(-1)
    bits = np.zeros(kmax.shape, np.int32)
    for i, c in enumerate(CONDITIONS[system].values()):
        if mode not in c.modes:
            continue
        v = np.asarray(getattr(gains, c.key), dtype=float)
        v = np.linalg.eigvalsh(v).min(axis=-1) if v.ndim == 3 else np.broadcast_to(v, kmax.shape)
        bound = np.array([c.bound(k) for k in kmax]) if c.needs_kmax else np.full(kmax.shape, c.bound(None))
        bits |= np.where(np.isfinite(bound) & ~(v > bound), np.int32(1 << i), np.int32(0))
    return bits


def bit_texts(system: str) -> list[str]:
    """The condition texts in bit order of :func:`violation_bits`."""
    return [c.text for c in CONDITIONS[system].values()]
