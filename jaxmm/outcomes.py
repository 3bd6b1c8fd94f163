"""The codes a rollout reports, their names and colours: defined here once, used everywhere.

Two kinds of code, both integers inside compiled code (never exceptions):

- **flags** (:class:`jaxmm.diagnostics.Diagnostics` ``flags``): a bitmask of
  problems met along the motion. Several can be raised in one rollout.
- **outcomes** (:func:`jaxmm.summaries.finalize` ``outcome``): one class per
  rollout, the cause met first (see :func:`jaxmm.summaries.finalize`).

The edges (CLI, store attributes, report legends) turn codes into the words and
colours below and read them from nowhere else.
"""

from __future__ import annotations

# --- flag bits (Diagnostics.flags) ---------------------------------------------------------------
FLAG_NONFINITE = 1  # a state or torque became NaN/inf
FLAG_FRENET_PLATFORM = 2  # the platform left its Frenet validity region, 1 - c l <= tol
FLAG_FRENET_ARM = 4  # the (nh,nh) tip left its Frenet validity region
FLAG_SINGULAR = 8  # K_l (nh,nh) or J (nh,h) near-singular (rcond < tol) or passed through singular (det sign change)

# In bit order; Diagnostics.first_step lists the first step of each flag in this order.
FLAG_NAMES = {
    FLAG_NONFINITE: "non-finite state or torque",
    FLAG_FRENET_PLATFORM: "platform Frenet validity lost (1 - c l <= 0)",
    FLAG_FRENET_ARM: "arm Frenet validity lost (1 - c l_m <= 0)",
    FLAG_SINGULAR: "K_l or J near-singular or crossed singular",
}
FLAG_BITS = tuple(FLAG_NAMES)

# --- outcome classes (summaries' "outcome") -------------------------------------------------------
CONVERGED, NOT_CONVERGED, DIVERGED, LEFT_FRENET, SINGULAR, UNRESOLVED = range(6)
OUTCOMES = ("converged", "not converged in time", "diverged", "left Frenet validity", "singular K_l/J",
            "numerically unresolved")  # fmt: skip
# One colour per outcome class (drawn in maps and legends); a code outside the table is drawn in UNKNOWN_COLOR.
OUTCOME_COLORS = ("#2ca02c", "#ff7f0e", "#d62728", "#9467bd", "#8c564b", "#7f7f7f")
UNKNOWN_COLOR = "#000000"
# Codes stored for runs that have none (a store's fill value before its chunk is written).
NO_OUTCOME = -1


def describe_flags(flags: int) -> list[str]:
    """Words for a flags bitmask (empty list: no problem met)."""
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]


def outcome_name(code: int) -> str:
    """The word for an outcome code (``"code N"`` for one outside the table)."""
    code = int(code)
    return OUTCOMES[code] if 0 <= code < len(OUTCOMES) else f"code {code}"


def outcome_color(code: int) -> str:
    code = int(code)
    return OUTCOME_COLORS[code] if 0 <= code < len(OUTCOME_COLORS) else UNKNOWN_COLOR


def flag_attrs() -> dict:
    """CF-style attributes of a flags variable: ``flag_masks`` and ``flag_meanings``."""
    return dict(flag_masks=list(FLAG_BITS), flag_meanings=" ".join(_cf_word(w) for w in FLAG_NAMES.values()))


def outcome_attrs() -> dict:
    """CF-style attributes of an outcome variable: ``flag_values`` and ``flag_meanings``."""
    return dict(flag_values=list(range(len(OUTCOMES))), flag_meanings=" ".join(_cf_word(w) for w in OUTCOMES))


def _cf_word(text: str) -> str:
    """CF flag meanings are blank-separated words: 'singular K_l/J' -> 'singular_K_l_J'."""
    out = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in text.split(" (")[0])
    while "__" in out:
        out = out.replace("__", "_")
    return out.strip("_")
