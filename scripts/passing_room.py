"""Room to pass on each track: where a car fits beside an opponent on the raceline.

    python scripts/passing_room.py TRACK [TRACK ...] [--clearance 0.03] [--opponent-speed 1.5]
    python scripts/passing_room.py --report EVAL_DIR/report.json [--max-width 2.0]

TRACK: a shipped name or a map yaml. With --report, the tracks of an evaluation report, its
overtake success beside each. Per track: width (m), the share of the lap with room on a side
(jaxrace.tracks.passing), the longest stretch (m), the stretches of at least 2 m and 4 m, and
the speeds' bound: the most distance (m) a passer on the raceline's speed profile gains on an
opponent at --opponent-speed over one stretch, and how many stretches give a whole pass
(PASS_GAIN_M). The last line printed is one JSON object
{"clearance_m", "need_m", "opponent_speed", "pass_gain_m", "tracks": [...]}.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from jaxrace.tracks.passing import PASS_GAIN_M, pass_gains, passing_room
    from jaxrace.tracks.registry import load_track

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tracks", nargs="*", help="shipped names or map yaml paths")
    ap.add_argument("--report", help="an evaluation report.json: its tracks and success")
    ap.add_argument("--max-width", type=float, default=None, help="m: only narrower tracks")
    ap.add_argument("--clearance", type=float, default=0.03,
                    help="m, to the opponent and to the wall")
    ap.add_argument("--opponent-speed", type=float, default=1.5,
                    help="m/s, the opponent's speed (capped by the raceline's profile)")
    args = ap.parse_args(argv)
    todo: dict[str, dict] = {t: {"track": t, "path": t} for t in args.tracks}
    if args.report:
        with open(args.report) as f:
            for r in json.load(f)["rows"]:
                todo.setdefault(r["track"], {"track": r["track"], "path": r["track_path"],
                                             "width_m": r["width_m"],
                                             "overtake_success": r["overtake_success"]})
    if not todo:
        ap.error("give tracks or --report")
    if not args.opponent_speed > 0:
        ap.error(f"--opponent-speed must be > 0 m/s, got {args.opponent_speed}")
    rows, need = [], None
    print("| track | width m | overtake success | room share | longest m | >= 2 m | >= 4 m | "
          "best gain m | passable |")
    print("|---|---|---|---|---|---|---|---|---|")
    for item in todo.values():
        t = load_track(item["path"])
        width = item.get("width_m", float(t.centerline[:, 2:4].sum(axis=1).mean()))
        if args.max_width is not None and width >= args.max_width:
            continue
        room = passing_room(t, clearance=args.clearance)
        need = room.need_m
        gains = pass_gains(t, room, args.opponent_speed)
        row = {"track": item["track"], "width_m": round(width, 3),
               "overtake_success": item.get("overtake_success"), "share": round(room.share, 3),
               "longest_m": round(room.longest_m, 2), "stretches_2m": room.count_at_least(2.0),
               "stretches_4m": room.count_at_least(4.0),
               "best_gain_m": round(max(gains, default=0.0), 2),
               "passable_stretches": sum(g >= PASS_GAIN_M for g in gains)}
        rows.append(row)
        succ = "-" if row["overtake_success"] is None else f"{row['overtake_success']:.2f}"
        print(f"| {row['track']} | {width:.2f} | {succ} | {row['share']:.2f} | "
              f"{row['longest_m']:.1f} | {row['stretches_2m']} | {row['stretches_4m']} | "
              f"{row['best_gain_m']:.2f} | {row['passable_stretches']} |",
              flush=True)
    print(json.dumps({"clearance_m": args.clearance, "need_m": need,
                      "opponent_speed": args.opponent_speed, "pass_gain_m": PASS_GAIN_M,
                      "tracks": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
