"""One row of a targets table, shared by ops/bench_ops.py and refine/bench_refine.py (they write the same table)."""

from __future__ import annotations


def target_row(
    what: str, target: str, measured: str, ratio: float | None, met: bool | None, evaluated: bool = True
) -> dict:
    """One target; ``evaluated=False``: measured off the target's size (a quick run), met is not claimed."""
    verdict = "-" if met is None else ("yes" if met else "**NO**")
    if met is not None and not evaluated:
        verdict = f"not evaluated (off-size: {'yes' if met else 'no'})"
    return {
        "what": what,
        "target": target,
        "measured": measured,
        "ratio": "" if ratio is None else f"{ratio:.1f}x",
        "met": verdict,
    }
