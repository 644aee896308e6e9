"""Compare training settings over seeds from their evaluation reports (jaxrace.eval.compare).

    python scripts/compare_evals.py pool=runs/eval_pool,runs/eval_pool_s1 \
        v2=runs/eval_pool_v2_s0,runs/eval_pool_v2_s1 [--json]

Each argument is NAME=DIR[,DIR...]: a setting and its evaluation folders (or report.json files),
one per training seed. Prints a markdown table per width band (held-out and trained-on apart):
success / collisions as the mean over the seeds and [min-max], over the tracks every report has.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxrace.eval.compare import CompareError, compare_reports


def _read(path: str) -> dict:
    p = Path(path)
    p = p / "report.json" if p.is_dir() else p
    if not p.is_file():
        raise SystemExit(f"compare_evals: no evaluation report at {p}")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"compare_evals: {p} is not JSON: {e}") from None


def parse_group(arg: str) -> tuple[str, list[dict]]:
    name, sep, dirs = arg.partition("=")
    if not sep or not name or not dirs:
        raise SystemExit(f"compare_evals: expected NAME=DIR[,DIR...], got {arg!r}")
    return name, [_read(d) for d in dirs.split(",") if d]


def _cell(r: dict, m: str) -> str:
    return f"{r[m + '_mean']:.2f} [{r[m + '_min']:.2f}-{r[m + '_max']:.2f}]"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("groups", nargs="+", help="NAME=DIR[,DIR...] per setting")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    groups = dict(parse_group(a) for a in args.groups)
    try:
        rows = compare_reports(groups)
    except CompareError as e:
        print(f"compare_evals: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    names = list(groups)
    print("| width band | set | tracks | " + " | ".join(
        f"{g} ({len(groups[g])} seeds): success / collisions" for g in names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    keys = list(dict.fromkeys((r["band"], r["trained"], r["tracks"]) for r in rows))
    for band, trained, n in keys:
        cells = []
        for g in names:
            r = next((x for x in rows if (x["band"], x["trained"], x["group"]) ==
                      (band, trained, g)), None)
            cells.append("-" if r is None else
                         f"{_cell(r, 'overtake_success')} / {_cell(r, 'collision_rate')}")
        print(f"| {band} | {'trained on' if trained else 'held-out'} | {n} | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
