"""Estimate health: the bit set a tick reports when λ̂2 must not be acted on, and its words.

Its own module, free of numpy and numba, so that processes which only report health (the
recorder) do not import the compiled tick.
"""

from __future__ import annotations

HEALTH_STALE = 1  # no new estimate for too long (round stalled, or the view went stale)
HEALTH_DISAGREE = 2  # neighbours' estimates differ by more than health_tolerance
HEALTH_AUDIT = 4  # the estimate is far from λ2 of the link-state view (e.g. locked on λ3)
HEALTH_RESET = 8  # the estimator diverged and restarted
HEALTH_INCOMPLETE = 16  # the view lacks robots (before the first release only)
HEALTH_DISCONNECTED = 32  # the estimate says the graph is split (λ̂2 ≤ 0)
HEALTH_NAMES = {
    HEALTH_STALE: "stale", HEALTH_DISAGREE: "disagree", HEALTH_AUDIT: "audit",
    HEALTH_RESET: "reset", HEALTH_INCOMPLETE: "incomplete", HEALTH_DISCONNECTED: "disconnected",
}


def health_names(bits: int) -> list[str]:
    """The reasons in a health bit set, e.g. 6 → ["disagree", "audit"]."""
    return [name for bit, name in HEALTH_NAMES.items() if bits & bit]


def health_event(previous: int, bits: int) -> str | None:
    """The `/events` message when an estimate's health changes, else None."""
    if bits == previous:
        return None
    if bits == 0:
        return "estimate trusted again"
    return "estimate untrusted (" + ", ".join(health_names(bits)) + "): a released robot holds"
