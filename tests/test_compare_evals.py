"""Settings compared over seeds (jaxrace.eval.compare, scripts/compare_evals.py) on hand-made
evaluation reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from jaxrace.eval.compare import CompareError, compare_reports

REPO = Path(__file__).resolve().parents[1]


def _row(track, width, success, coll, trained=False, opponent="pure_pursuit:1.5"):
    return dict(track=track, label="policy", opponent=opponent, trained=trained, width_m=width,
                length_m=50.0, episodes=100, overtake_success=success, collision_rate=coll)


def _report(*rows):
    return {"rows": list(rows)}


def test_band_means_and_ranges_over_seeds_on_common_tracks():
    a1 = _report(_row("n1", 1.0, 0.2, 0.1), _row("n2", 1.1, 0.4, 0.3), _row("w1", 2.5, 1.0, 0.0),
                 _row("extra", 1.0, 1.0, 0.0))  # only in this report: left out everywhere
    a2 = _report(_row("n1", 1.0, 0.0, 0.0), _row("n2", 1.1, 0.2, 0.1), _row("w1", 2.5, 0.8, 0.2))
    b1 = _report(_row("n1", 1.0, 0.9, 0.0), _row("n2", 1.1, 0.7, 0.1), _row("w1", 2.5, 0.5, 0.5))
    rows = compare_reports({"a": [a1, a2], "b": [b1]})
    got = {(r["band"], r["group"]): r for r in rows}
    na = got[("< 1.2 m", "a")]
    assert na["tracks"] == 2 and na["seeds"] == 2
    assert na["overtake_success_seeds"] == pytest.approx([0.3, 0.1])
    assert na["overtake_success_mean"] == pytest.approx(0.2)
    assert (na["overtake_success_min"], na["overtake_success_max"]) == pytest.approx((0.1, 0.3))
    assert na["collision_rate_mean"] == pytest.approx(0.125)
    assert got[("< 1.2 m", "b")]["overtake_success_mean"] == pytest.approx(0.8)
    assert got[("> 2 m", "a")]["overtake_success_max"] == pytest.approx(1.0)
    assert ("1.2-2 m", "a") not in got  # no track in that band


def test_refuses_reports_that_cannot_be_compared():
    a = _report(_row("n1", 1.0, 0.2, 0.1))
    with pytest.raises(CompareError, match="different opponents"):
        compare_reports({"a": [a], "b": [_report(_row("n1", 1.0, 0.2, 0.1,
                                                      opponent="pure_pursuit:2.0"))]})
    with pytest.raises(CompareError, match="start their races differently"):
        compare_reports({"a": [a], "b": [dict(_report(_row("n1", 1.0, 0.2, 0.1)),
                                              start_alongside_m=[0.1, 1.5])]})
    with pytest.raises(CompareError, match="no track in common"):
        compare_reports({"a": [a], "b": [_report(_row("n9", 1.0, 0.2, 0.1))]})
    with pytest.raises(CompareError, match="no policy rows"):
        compare_reports({"a": [a], "b": [_report()]})
    with pytest.raises(CompareError, match="at least one report"):
        compare_reports({"a": []})


def test_script_prints_the_table(tmp_path):
    for name, s in (("s0", 0.2), ("s1", 0.4)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "report.json").write_text(json.dumps(_report(_row("n1", 1.0, s, 0.0))))
    out = subprocess.run([sys.executable, str(REPO / "scripts/compare_evals.py"),
                          f"x={tmp_path / 's0'},{tmp_path / 's1'}"], capture_output=True,
                         text=True, check=True).stdout
    assert "| < 1.2 m | held-out | 1 | 0.30 [0.20-0.40] / 0.00 [0.00-0.00] |" in out
    bad = subprocess.run([sys.executable, str(REPO / "scripts/compare_evals.py"), "x"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "NAME=DIR" in bad.stderr
