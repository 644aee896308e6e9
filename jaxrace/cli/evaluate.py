"""Evaluate a trained policy (car 0, deterministic mean actions) against an opponent.

    python scripts/evaluate.py CHECKPOINT|none [--episodes 200] [--opponent self|pure_pursuit:1.5 ...]
        [--track NAME|PATH ...] [--opponent-state true|estimated] [--estimated-episodes 20]
        [--baselines] [--out DIR] [--max-time 60] [--seed 0] [--no-pictures]

Per track and opponent it reports overtake success, collision rates (wall / car), time to the
first overtake (s), laps, lap time (s) and its ratio to the raceline's lap time at the 3 m/s
cap, mean lateral deviation from the raceline (m) and steering smoothness (mean |d steer| per
second, rad/s); with --baselines (or CHECKPOINT `none`) the same for pure pursuit and
follow-the-gap as ego. The opponent starts 2-8 m ahead (--start-gap). All episodes of one
(track, opponent, driver) run as one vmapped, jitted program.

--opponent-state estimated adds the closed loop of issue 7: the ego's opponent slots come from
the LiDAR/camera OpponentEstimator instead of the truth, stepped host-side for
--estimated-episodes episodes, side by side with the same episodes on true states (both in full
scan mode with 0.01 m LiDAR noise, as the estimator's study).

Writes DIR/report.md, DIR/report.json and pictures (trajectory PNG, replay GIF/MP4, rate bars,
training curves when the checkpoint's run folder has metrics.csv). The LAST printed line is one
JSON object with the first (track, opponent, driver) row's headline metrics and `per_track`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxrace.eval import evaluate as E

HEADLINE = ("overtake_success", "collision_rate", "wall_collision_rate", "car_collision_rate",
            "time_to_overtake_s", "laps", "lap_time_s", "lap_time_ratio", "lateral_dev_m",
            "steer_rate_rad_s", "episodes")
TABLE_COLS = (("driver", "label", "{}"), ("success", "overtake_success", "{:.2f}"),
              ("coll", "collision_rate", "{:.2f}"), ("wall", "wall_collision_rate", "{:.2f}"),
              ("car", "car_collision_rate", "{:.2f}"), ("t_ot s", "time_to_overtake_s", "{:.1f}"),
              ("laps", "laps", "{:.2f}"), ("lap s", "lap_time_s", "{:.1f}"),
              ("lap/ref", "lap_time_ratio", "{:.2f}"), ("lat m", "lateral_dev_m", "{:.3f}"),
              ("dsteer rad/s", "steer_rate_rad_s", "{:.3f}"), ("v m/s", "mean_speed_m_s", "{:.2f}"),
              ("eps", "episodes", "{}"))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", help="checkpoint dir (or its run dir), or 'none' for baselines")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--opponent", action="append", default=None,
                    help="self | pure_pursuit:SPEED | follow_the_gap:SPEED (repeatable; "
                         "default pure_pursuit:1.5)")
    ap.add_argument("--track", action="append", default=None,
                    help="track name or map yaml (repeatable; default: the checkpoint's "
                         "training tracks, else 'default')")
    ap.add_argument("--opponent-state", choices=("true", "estimated"), default="true")
    ap.add_argument("--estimated-episodes", type=int, default=20)
    ap.add_argument("--baselines", action="store_true",
                    help="also evaluate pure pursuit and follow-the-gap as ego")
    ap.add_argument("--pp-speed", type=float, default=2.5, help="m/s of the pure-pursuit ego")
    ap.add_argument("--ftg-speed", type=float, default=2.0,
                    help="max m/s of the follow-the-gap ego")
    ap.add_argument("--max-time", type=float, default=60.0, help="s per episode")
    ap.add_argument("--start-gap", type=float, nargs=2, default=(2.0, 8.0), metavar=("MIN", "MAX"),
                    help="m, opponent's head start along the raceline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output dir (default: eval_<checkpoint name>)")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--replay-frames", type=int, default=120)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.estimated_episodes < 1:
        ap.error("--estimated-episodes must be >= 1")
    if args.max_time <= 0:
        ap.error("--max-time must be > 0")
    try:
        args.opponents = [E.parse_opponent(s) for s in (args.opponent or ["pure_pursuit:1.5"])]
        args.opp_specs = list(args.opponent or ["pure_pursuit:1.5"])
    except ValueError as e:
        ap.error(str(e))
    return args


def fmt_table(rows) -> str:
    head = [c[0] for c in TABLE_COLS]
    body = []
    for r in rows:
        cells = []
        for _, k, f in TABLE_COLS:
            v = r.get(k)
            cells.append("-" if v is None else f.format(v))
        body.append(cells)
    w = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(head))]
    lines += ["  ".join(c.rjust(w[i]) for i, c in enumerate(b)) for b in body]
    return "\n".join(lines)


def md_table(rows, extra=()) -> str:
    cols = list(extra) + [(c[0], c[1], c[2]) for c in TABLE_COLS]
    out = ["| " + " | ".join(c[0] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join("-" if r.get(k) is None else f.format(r.get(k))
                                     for _, k, f in cols) + " |")
    return "\n".join(out)


def pick_episode(rec) -> int:
    """Index of an episode worth replaying: an overtake success, else any overtake, else 0."""
    ok = (rec["overtakes"] > 0) & (rec["ahead"] > 0)
    for m in (ok, rec["t_overtake"] >= 0, rec["crashed"] > 0):
        if m.any():
            return int(np.argmax(m))
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    from jaxrace.eval import plots
    from jaxrace.tracks.registry import load_trackset
    from jaxrace.train.checkpoint import CheckpointError

    t_all = time.perf_counter()
    ck = None if args.checkpoint.lower() == "none" else Path(args.checkpoint)
    policy = None
    tracks = args.track
    if ck is not None:
        first = tracks[0] if tracks else None
        ts0, _ = load_trackset([first] if first else ["default"])
        try:
            policy = E.load_policy(ck, ts0)
        except (CheckpointError, OSError, ValueError, KeyError) as e:
            print(f"error: cannot load checkpoint {ck}: {e}", file=sys.stderr)
            return 2
        if not tracks:
            tracks = list(policy.config.track)
    tracks = tracks or ["default"]
    drivers = [E.Driver("policy")] if policy is not None else []
    if args.baselines or policy is None:
        drivers += [E.Driver("pure_pursuit", args.pp_speed), E.Driver("follow_the_gap",
                                                                       args.ftg_speed)]
    name = "baselines" if ck is None else (ck.name if ck.name != "checkpoint" else ck.parent.name)
    out = Path(args.out or f"eval_{name}")
    out.mkdir(parents=True, exist_ok=True)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    rows, est_rows, pictures = [], [], []
    for tname in tracks:
        try:
            ts, data = load_trackset([tname])
        except (OSError, ValueError, KeyError) as e:
            print(f"error: cannot load track {tname!r}: {e}", file=sys.stderr)
            return 2
        td = data[0]
        ref = td.lap_time_at_cap(3.0)
        env, envp = E.eval_env(ts, policy, max_time=args.max_time, start_gap=args.start_gap)
        cdt = E.control_dt(env, envp)
        for spec, opp in zip(args.opp_specs, args.opponents):
            recs = {}
            for drv in drivers:
                run = E.make_episodes(env, envp, drv, opp, policy)
                pp = policy.pparams if policy is not None else None
                t0 = time.perf_counter()
                run.compile(pp, keys)
                t1 = time.perf_counter()
                rec = run(pp, keys)
                t2 = time.perf_counter()
                row = dict(track=td.name, opponent=spec, label=drv.label,
                           **E.summarize(rec, ref, cdt), compile_s=round(t1 - t0, 2),
                           eval_s=round(t2 - t1, 2))
                rows.append(row)
                recs[drv.label] = rec
                print(f"[{td.name} vs {spec}] {drv.label}: {args.episodes} episodes in "
                      f"{t2 - t1:.1f} s (+{t1 - t0:.1f} s compile)", file=sys.stderr)
            here = [r for r in rows if r["track"] == td.name and r["opponent"] == spec]
            print(f"\n== track {td.name}, opponent {spec} (ref lap {ref:.1f} s at 3 m/s) ==")
            print(fmt_table(here))
            main_drv = drivers[0]
            est_trace = None
            if args.opponent_state == "estimated":
                if policy is None:
                    print("note: --opponent-state estimated needs a policy; skipped "
                          "(the baselines ignore the opponent's state)", file=sys.stderr)
                else:
                    envf, envpf = E.eval_env(ts, policy, scan_mode="full", max_time=args.max_time,
                                             start_gap=args.start_gap, sensor_noise=True,
                                             lidar_noise_std=0.01, lidar_offset=0.05)
                    ke = keys[:args.estimated_episodes]
                    t0 = time.perf_counter()
                    rec_t = E.make_episodes(envf, envpf, main_drv, opp, policy)(policy.pparams,
                                                                                ke)
                    t1 = time.perf_counter()
                    rec_e, est_trace = E.run_estimated(envf, envpf, main_drv, opp, policy, ke,
                                                       seed=args.seed)
                    t2 = time.perf_counter()
                    for st_name, r, dt_s in (("true", rec_t, t1 - t0), ("estimated", rec_e,
                                                                         t2 - t1)):
                        est_rows.append(dict(track=td.name, opponent=spec, label=main_drv.label,
                                             opponent_state=st_name,
                                             **E.summarize(r, ref, cdt), eval_s=round(dt_s, 2)))
                    print("closed loop (true vs estimated opponent state):")
                    print(fmt_table([dict(r, label=f"{r['label']} [{r['opponent_state']}]")
                                     for r in est_rows[-2:]]))
            if args.no_pictures:
                continue
            tag = f"{td.name}_{spec.replace(':', '').replace('.', 'p')}"
            pics = {"track": td.name, "opponent": spec, "driver": main_drv.label}
            idx = pick_episode(recs[main_drv.label])
            envf, envpf = E.eval_env(ts, policy, scan_mode="full", max_time=args.max_time,
                                     start_gap=args.start_gap)
            _, trace = E.make_trace(envf, envpf, main_drv, opp, policy)(
                policy.pparams if policy is not None else None, keys[idx])
            pics["trajectory"] = plots.plot_trajectory(
                td, trace, out / f"trajectory_{tag}.png",
                title=f"{td.name}: {main_drv.label} vs {spec} (episode {idx})").name
            if len(rows) == len(here) or est_trace is not None:  # first pair, or estimated
                rp = plots.make_replay(td, est_trace if est_trace is not None else trace,
                                       out / f"replay_{tag}", max_frames=args.replay_frames)
                pics["replay"] = [p.name for p in rp]
            if len(here) > 1:
                pics["bars"] = plots.plot_metric_bars(here, out / f"rates_{tag}.png").name
            pictures.append(pics)
    if ck is not None and not args.no_pictures:
        run_dir = ck if (ck / "metrics.csv").is_file() else ck.parent
        if (run_dir / "metrics.csv").is_file():
            try:
                plots.plot_training_curves(run_dir / "metrics.csv", out / "training_curves.png")
                pictures.append({"training_curves": "training_curves.png"})
            except ValueError as e:
                print(f"note: no training curves: {e}", file=sys.stderr)
    total = time.perf_counter() - t_all
    doc = {"checkpoint": str(ck) if ck else None,
               "policy_update": policy.update if policy else None, "episodes": args.episodes,
               "max_time_s": args.max_time, "start_gap_m": list(args.start_gap), "seed": args.seed,
               "tracks": tracks, "opponents": args.opp_specs, "rows": rows, "closed_loop": est_rows,
               "pictures": pictures, "total_s": round(total, 1)}
    (out / "report.json").write_text(json.dumps(doc, indent=1, default=str))
    write_markdown(out / "report.md", doc)
    head = rows[0]
    last = {k: head.get(k) for k in HEADLINE}
    last.update(track=head["track"], opponent=head["opponent"], driver=head["label"],
                report=str(out / "report.md"), total_s=round(total, 1),
                per_track=[{k: r.get(k) for k in ("track", "opponent", "label") + HEADLINE}
                           for r in rows])
    if est_rows:
        last["closed_loop"] = [{k: r.get(k) for k in ("track", "opponent", "opponent_state",
                                                      "overtake_success", "collision_rate",
                                                      "episodes")} for r in est_rows]
    print(json.dumps(last))
    return 0


def write_markdown(path: Path, doc: dict) -> None:
    lines = ["# Evaluation report", "",
             f"- checkpoint: `{doc['checkpoint'] or 'none (baselines only)'}`"
             + (f" (update {doc['policy_update']})" if doc.get("policy_update") else ""),
             (f"- {doc['episodes']} episodes per row, {doc['max_time_s']:g} s each, opponent "
             f"starts {doc['start_gap_m'][0]:g}-{doc['start_gap_m'][1]:g} m ahead, seed "
             f"{doc['seed']}; deterministic (mean) policy actions"),
             f"- total time {doc['total_s']} s", "",
             ("Columns: success = overtook and ahead at the end without crashing; coll / wall / "
             "car = ego crash rate / ego wall hits / car-car contact; t_ot = mean time of the "
             "first overtake; lap s = first lap from the standing start; lap/ref = that over "
             "the raceline's lap time at the 3 m/s cap; lat = mean |lateral error| to the "
             "raceline; dsteer = mean |change of steering| per second."), ""]
    pairs = list(dict.fromkeys((r["track"], r["opponent"]) for r in doc["rows"]))
    for t, o in pairs:
        here = [r for r in doc["rows"] if r["track"] == t and r["opponent"] == o]
        ref = here[0].get("lap_time_ref_s")
        lines += [f"## {t} vs {o}", "", f"Reference lap time at 3 m/s: {ref:.1f} s" if ref
                  else "", "", md_table(here), ""]
        cl = [r for r in doc["closed_loop"] if r["track"] == t and r["opponent"] == o]
        if cl:
            lines += ["Closed loop, opponent state true vs estimated (same episodes):", "",
                      md_table(cl, extra=[("state", "opponent_state", "{}")]), ""]
        for p in doc["pictures"]:
            if p.get("track") == t and p.get("opponent") == o:
                if "trajectory" in p:
                    lines += [f"![trajectory]({p['trajectory']})", ""]
                for f in p.get("replay", []):
                    lines += [f"![replay]({f})" if f.endswith(".gif") else f"[replay video]({f})",
                              ""]
                if "bars" in p:
                    lines += [f"![rates]({p['bars']})", ""]
    for p in doc["pictures"]:
        if "training_curves" in p:
            lines += ["## Training curves", "", f"![training curves]({p['training_curves']})", ""]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
