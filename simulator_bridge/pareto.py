"""Which controller is better: dominance on comfort and energy, as a pure function over KPI points.

A point is better than another only if it is not worse on the other goals: lower occupied
violation AND lower cooling energy. The mean daily peak-window load is the third figure, shown
beside the two but not part of "better on both" (CONTROL.md, how to judge a controller).

    candidate = ControlPoint("modnn", 1.2, 2050.0, 1300.0)
    refs = [ControlPoint("pi_23.75", 1.01, 2086.0, 1743.0), ...]
    compare_with_references(candidate, refs)["references_better_on_both"]  # [] = none beats it on both

Lower is better on every axis. Values equal to the last digit count as "equal", never "better".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

BETTER, WORSE, EQUAL = "better", "worse", "equal"


@dataclass(frozen=True)
class ControlPoint:
    """One controller's KPIs on the compared days."""

    name: str
    violation_ch_per_day: float  # occupied violation, degC*h per day (mean)
    energy_kwh: float  # cooling energy over the compared days
    mean_daily_peak_w: float | None = None  # mean daily peak 15-min cooling in the peak window


def _cmp(a: float | None, b: float | None) -> str | None:
    """How a stands against b when lower is better: "better", "worse", "equal" (None if unknown)."""
    if a is None or b is None:
        return None
    if a < b:
        return BETTER
    if a > b:
        return WORSE
    return EQUAL


def better_on_both(a: ControlPoint, b: ControlPoint) -> bool:
    """True if a has strictly less occupied violation AND strictly less cooling energy than b."""
    return a.violation_ch_per_day < b.violation_ch_per_day and a.energy_kwh < b.energy_kwh


def dominates(a: ControlPoint, b: ControlPoint) -> bool:
    """True if a is no worse than b on violation and energy and strictly better on at least one."""
    no_worse = a.violation_ch_per_day <= b.violation_ch_per_day and a.energy_kwh <= b.energy_kwh
    return no_worse and (a.violation_ch_per_day < b.violation_ch_per_day or a.energy_kwh < b.energy_kwh)


def pareto_front(points: Sequence[ControlPoint]) -> list[ControlPoint]:
    """The points no other point dominates (violation vs energy), sorted by violation."""
    front = [p for p in points if not any(dominates(q, p) for q in points if q is not p)]
    return sorted(front, key=lambda p: (p.violation_ch_per_day, p.energy_kwh))


def _scales(points: Sequence[ControlPoint]) -> tuple[float, float]:
    """Each axis' spread over the points (1 where they do not spread): distances in comparable units."""
    v = [p.violation_ch_per_day for p in points]
    e = [p.energy_kwh for p in points]
    return (max(v) - min(v)) or 1.0, (max(e) - min(e)) or 1.0


def compare_with_references(candidate: ControlPoint, references: Sequence[ControlPoint]) -> dict[str, Any]:
    """Compare a candidate controller with reference controllers on the same days.

    Returns a JSON-ready record:
    - "per_reference": for each reference, how the candidate stands against it on violation,
      energy and peak ("better" / "worse" / "equal"), and whether either is better on both
      violation and energy;
    - "references_better_on_both": names of the references with less violation AND less energy
      than the candidate (the verdict: empty means no reference beats the candidate outright);
    - "references_dominating": names of the references that dominate it (no worse on both,
      better on one);
    - "candidate_on_front": no reference dominates the candidate;
    - "reference_front": the references no other reference dominates;
    - "best_reference": among the references no other reference dominates, the one nearest to
      the candidate, each axis scaled by the spread of all the points (None without references).
    """
    if not references:
        return {
            "candidate": candidate.name,
            "per_reference": [],
            "references_better_on_both": [],
            "references_dominating": [],
            "candidate_on_front": True,
            "reference_front": [],
            "best_reference": None,
        }
    per_reference = []
    for ref in references:
        per_reference.append(
            {
                "name": ref.name,
                "violation": _cmp(candidate.violation_ch_per_day, ref.violation_ch_per_day),
                "energy": _cmp(candidate.energy_kwh, ref.energy_kwh),
                "peak": _cmp(candidate.mean_daily_peak_w, ref.mean_daily_peak_w),
                "candidate_better_on_both": better_on_both(candidate, ref),
                "reference_better_on_both": better_on_both(ref, candidate),
                "reference_dominates": dominates(ref, candidate),
            }
        )
    sv, se = _scales([candidate, *references])
    front = pareto_front(references)
    best = min(
        front,
        key=lambda r: math.hypot(
            (r.violation_ch_per_day - candidate.violation_ch_per_day) / sv,
            (r.energy_kwh - candidate.energy_kwh) / se,
        ),
    )
    return {
        "candidate": candidate.name,
        "per_reference": per_reference,
        "references_better_on_both": [c["name"] for c in per_reference if c["reference_better_on_both"]],
        "references_dominating": [c["name"] for c in per_reference if c["reference_dominates"]],
        "candidate_on_front": not any(c["reference_dominates"] for c in per_reference),
        "reference_front": [r.name for r in front],
        "best_reference": best.name,
    }
