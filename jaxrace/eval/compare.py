"""Settings compared over several training seeds: evaluation reports grouped by setting, each
band's success and collisions as the mean and range over the group's seeds.

One seed per setting cannot rank settings whose seeds spread further than their difference
(docs/decisions.md measures that spread), so a comparison reads whole groups. Every cell covers
the same tracks: the tracks present in every report given, so a report that evaluated more does
not shift its band.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from jaxrace.eval.evaluate import WIDTH_BANDS, band_summary

__all__ = ["compare_reports", "CompareError"]

METRICS = ("overtake_success", "collision_rate")


class CompareError(ValueError):
    """Reports that cannot be compared (different opponents or starts, no common track, no
    rows)."""


def _policy_rows(report: dict, name: str) -> list[dict]:
    rows = [r for r in report.get("rows", []) if r.get("label") == "policy"]
    if not rows:
        raise CompareError(f"report {name} has no policy rows")
    return rows


def compare_reports(groups: Mapping[str, Sequence[dict]], bands=WIDTH_BANDS,
                    key: str = "width_m") -> list[dict]:
    """One dict per (band, trained, group): band, trained, tracks, group, seeds (the reports
    in the group), and for each metric (overtake_success, collision_rate) its mean, min, max
    over the seeds and the per-seed values (`<metric>_seeds`), each seed's value being its
    band mean (`band_summary`) over the tracks common to all the reports.

    groups: setting name -> evaluation reports (`report.json` dicts of `jaxrace-evaluate`),
    one per training seed. Every report must race the same opponent from the same starts."""
    if not groups or any(len(v) == 0 for v in groups.values()):
        raise CompareError("give at least one report per group")
    rows = {(g, i): _policy_rows(r, f"{g}[{i}]")
            for g, reps in groups.items() for i, r in enumerate(reps)}
    opps = {(g, i): {r.get("opponent") for r in rs} for (g, i), rs in rows.items()}
    first = next(iter(opps.values()))
    bad = [f"{g}[{i}]: {sorted(map(str, o))}" for (g, i), o in opps.items() if o != first]
    if bad:
        raise CompareError(f"the reports race different opponents ({sorted(map(str, first))} "
                           f"in the first; {'; '.join(bad)})")
    starts = {(g, i): str(r.get("start_alongside_m")) for g, reps in groups.items()
              for i, r in enumerate(reps)}
    if len(set(starts.values())) > 1:
        raise CompareError("the reports start their races differently (start_alongside_m: "
                           + "; ".join(f"{g}[{i}]: {v}" for (g, i), v in starts.items()) + ")")
    common = set.intersection(*({r["track"] for r in rs} for rs in rows.values()))
    if not common:
        raise CompareError("the reports have no track in common")
    per: dict[tuple[str, bool, str], list[dict]] = {}
    tracks: dict[tuple[str, bool], int] = {}
    for (g, _), rs in rows.items():
        for b in band_summary([r for r in rs if r["track"] in common], bands, key):
            per.setdefault((b["band"], b["trained"], g), []).append(b)
            tracks[(b["band"], b["trained"])] = b["tracks"]
    out = []
    for name, _, _ in bands:
        for trained in (True, False):
            for g in groups:
                got = per.get((name, trained, g))
                if not got:
                    continue
                row = dict(band=name, trained=trained, tracks=tracks[(name, trained)], group=g,
                           seeds=len(got))
                for m in METRICS:
                    v = np.array([b[m] for b in got], float)
                    row.update({f"{m}_mean": float(v.mean()), f"{m}_min": float(v.min()),
                                f"{m}_max": float(v.max()), f"{m}_seeds": v.tolist()})
                out.append(row)
    return out
