"""Evaluate a trained policy (car 0) against an opponent, with measured reference laps.

    jaxrace-evaluate RUN|CHECKPOINT|none [--episodes 200] [--opponent pure_pursuit:1.5 ...]
        [--track NAME|PATH ...] [--solo-episodes 32] [--max-time S] [--stochastic]
        [--opponent-state true|estimated] [--estimated-episodes 20] [--baselines]
        [--start-gap 2 8] [--seed 0] [--out DIR] [--no-pictures] [--debug]

Per track and opponent (`jaxrace.eval.evaluate.evaluate_track`): race episodes from a standing
start with the opponent 2-8 m ahead, the policy alone (flying and first laps) and the raceline
reference driver alone, all in the same env from the same starts. Metric definitions: the table
in `jaxrace.eval.metrics` (and the README). Actions are the deterministic mean unless
--stochastic; the horizon is the policy's training episode length unless --max-time is given.
With --baselines (or CHECKPOINT `none`) pure pursuit and follow-the-gap drive as ego too.

--opponent-state estimated adds the closed loop: the same episodes with the ego's observation
built by the car's ObservationBuilder from the true opponent state and from the
OpponentEstimator's (full scan mode, 0.01 m LiDAR noise), side by side.

Writes DIR/report.md, DIR/report.json and pictures. The LAST printed line is one JSON object: the
first driver's metrics pooled over the tracks for the first opponent, with `per_track` rows
(each with its own reference), `action_std`, `stochastic`, `max_time_s` and the non-finite
action counts (`nonfinite_actions_flag` true when any driver produced one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxrace.cli._errors import add_debug_flag, cli_main
from jaxrace.eval import evaluate as E
from jaxrace.eval import metrics as M

HEADLINE = ("overtake_success", "collision_rate", "episodes", "solo_lap_time_s",
            "solo_lap_ratio", "race_lap_time_s", "time_lost_to_traffic_s",
            "opponent_solo_crash_rate", "time_to_overtake_s", "reference_lap_time_s",
            "solo_start_lap_time_s", "wall_collision_rate", "car_collision_rate", "laps",
            "max_time_s", "nonfinite_actions_ego", "nonfinite_actions_opponent",
            "nonfinite_actions_flag")
TABLE_COLS = (("driver", "label", "{}"), ("success", "overtake_success", "{:.2f}"),
              ("coll", "collision_rate", "{:.2f}"), ("wall", "wall_collision_rate", "{:.2f}"),
              ("car", "car_collision_rate", "{:.2f}"),
              ("opp solo", "opponent_solo_crash_rate", "{:.2f}"),
              ("t_ot s", "time_to_overtake_s", "{:.1f}"), ("laps", "laps", "{:.2f}"),
              ("race lap s", "race_lap_time_s", "{:.2f}"),
              ("solo lap s", "solo_lap_time_s", "{:.2f}"),
              ("ref lap s", "reference_lap_time_s", "{:.2f}"),
              ("solo/ref", "solo_lap_ratio", "{:.3f}"),
              ("lost s", "time_lost_to_traffic_s", "{:.2f}"),
              ("lat m", "lateral_dev_m", "{:.3f}"), ("v m/s", "mean_speed_m_s", "{:.2f}"),
              ("nonfinite", "nonfinite_actions_ego", "{}"), ("eps", "episodes", "{}"))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", help="run dir or its checkpoint/, or 'none' for baselines")
    ap.add_argument("--episodes", type=int, default=200, help="race episodes per row")
    ap.add_argument("--solo-episodes", type=int, default=32,
                    help="episodes of the solo and reference laps per track (0: skip)")
    ap.add_argument("--opponent", action="append", default=None,
                    help="self | pure_pursuit:SPEED | follow_the_gap:SPEED (repeatable; "
                         "default pure_pursuit:1.5)")
    ap.add_argument("--track", action="append", default=None,
                    help="track name or map yaml (repeatable; default: the checkpoint's "
                         "training tracks, else 'default')")
    ap.add_argument("--stochastic", action="store_true",
                    help="sample the policy's actions (default: deterministic mean)")
    ap.add_argument("--opponent-state", choices=("true", "estimated"), default="true")
    ap.add_argument("--estimated-episodes", type=int, default=20)
    ap.add_argument("--baselines", action="store_true",
                    help="also evaluate pure pursuit and follow-the-gap as ego")
    ap.add_argument("--pp-speed", type=float, default=2.5, help="m/s of the pure-pursuit ego")
    ap.add_argument("--ftg-speed", type=float, default=2.0,
                    help="max m/s of the follow-the-gap ego")
    ap.add_argument("--max-time", type=float, default=None,
                    help="s per race episode (default: the policy's training max_time)")
    ap.add_argument("--start-gap", type=float, nargs=2, default=(2.0, 8.0), metavar=("MIN", "MAX"),
                    help="m, opponent's head start along the raceline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output dir (default: eval_<run name>)")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--replay-frames", type=int, default=120)
    add_debug_flag(ap)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    if args.solo_episodes < 0:
        ap.error("--solo-episodes must be >= 0")
    if args.estimated_episodes < 1:
        ap.error("--estimated-episodes must be >= 1")
    if args.max_time is not None and not args.max_time > 0:
        ap.error("--max-time must be > 0")
    try:
        args.opp_specs = list(args.opponent or ["pure_pursuit:1.5"])
        args.opponents = [E.parse_opponent(s) for s in args.opp_specs]
    except ValueError as e:
        ap.error(str(e))
    return args


def fmt_table(rows) -> str:
    head = [c[0] for c in TABLE_COLS]
    body = [["-" if r.get(k) is None else f.format(r.get(k)) for _, k, f in TABLE_COLS]
            for r in rows]
    w = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(head))]
    lines += ["  ".join(c.rjust(w[i]) for i, c in enumerate(b)) for b in body]
    return "\n".join(lines)


def md_table(rows, extra=()) -> str:
    cols = list(extra) + list(TABLE_COLS)
    out = ["| " + " | ".join(c[0] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join("-" if r.get(k) is None else f.format(r.get(k))
                                     for _, k, f in cols) + " |")
    return "\n".join(out)


def pick_episode(rec) -> int:
    """Index of an episode worth replaying: a strict success, else a pass, else a crash, else 0."""
    for m in (M.successes(rec), rec["ever_passed"], rec["ego_crashed"]):
        m = np.asarray(m, bool)
        if m.any():
            return int(np.argmax(m))
    return 0


@cli_main
def main(argv=None) -> int:
    args = parse_args(argv)
    from jaxrace.env.drivers import ScriptedDriver
    from jaxrace.eval import plots
    from jaxrace.tracks.registry import load_trackset
    from jaxrace.train.policy import load_policy, resolve_checkpoint

    t_all = time.perf_counter()
    ck = None if args.checkpoint.lower() == "none" else resolve_checkpoint(args.checkpoint)
    policy = load_policy(ck) if ck is not None else None
    tracks = args.track or (list(policy.config.track) if policy is not None else ["default"])
    drivers = [E.Driver("policy")] if policy is not None else []
    if args.baselines or policy is None:
        drivers += [ScriptedDriver("pure_pursuit", args.pp_speed),
                    ScriptedDriver("follow_the_gap", args.ftg_speed)]
    name = "baselines" if ck is None else (ck.parent.name if ck.name == "checkpoint" else ck.name)
    out = Path(args.out or f"eval_{name}")
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    solo_keys = keys[:min(args.solo_episodes, args.episodes)] if args.solo_episodes else None
    loaded = [(t, *load_trackset([t])) for t in tracks]  # every track checked before any work
    out.mkdir(parents=True, exist_ok=True)
    rows, est_rows, pictures, cache = [], [], [], {}
    pp = policy.pparams if policy is not None else None
    cfg = policy.config if policy is not None else None
    for _, ts, data in loaded:
        td = data[0]
        for spec, opp in zip(args.opp_specs, args.opponents):
            recs = {}
            for drv in drivers:
                t0 = time.perf_counter()
                row, rec = E.evaluate_track(ts, td, drv, opp, policy, keys,
                                            solo_keys=solo_keys, max_time=args.max_time,
                                            start_gap=args.start_gap,
                                            stochastic=args.stochastic, reference_cache=cache,
                                            return_record=True)
                recs[drv.label] = rec
                rows.append(dict(track=td.name, opponent=spec, label=drv.label, **row,
                                 eval_s=round(time.perf_counter() - t0, 2)))
                print(f"[{td.name} vs {spec}] {drv.label}: {args.episodes} episodes in "
                      f"{time.perf_counter() - t0:.1f} s (compile included)", file=sys.stderr)
            here = [r for r in rows if r["track"] == td.name and r["opponent"] == spec]
            print(f"\n== track {td.name}, opponent {spec} ==")
            print(fmt_table(here))
            main_drv = drivers[0]
            est_trace = None
            if args.opponent_state == "estimated":
                if policy is None:
                    print("note: --opponent-state estimated needs a policy; skipped "
                          "(the baselines ignore the opponent's state)", file=sys.stderr)
                else:
                    envf, envpf = E.eval_env(ts, cfg, scan_mode="full", max_time=args.max_time,
                                             start_gap=args.start_gap, sensor_noise=True,
                                             lidar_noise_std=0.01, lidar_offset=0.05)
                    ke = keys[:args.estimated_episodes]
                    cdt = E.control_dt(envf, envpf)
                    for st_name in ("true", "estimated"):
                        t0 = time.perf_counter()
                        r, tr = E.run_closed_loop(envf, envpf, opp, policy, ke, st_name,
                                                  seed=args.seed, stochastic=args.stochastic)
                        est_rows.append(dict(track=td.name, opponent=spec, label="policy",
                                             opponent_state=st_name, **M.summarize(r, cdt),
                                             eval_s=round(time.perf_counter() - t0, 2)))
                        est_trace = tr
                    print("closed loop (ObservationBuilder, true vs estimated opponent state):")
                    print(fmt_table([dict(r, label=f"policy [{r['opponent_state']}]")
                                     for r in est_rows[-2:]]))
            if args.no_pictures:
                continue
            tag = f"{td.name}_{spec.replace(':', '').replace('.', 'p')}"
            pics = {"track": td.name, "opponent": spec, "driver": main_drv.label}
            envf, envpf = E.eval_env(ts, cfg, scan_mode="full", max_time=args.max_time,
                                     start_gap=args.start_gap)
            idx = pick_episode(recs[main_drv.label])
            _, trace = E.make_trace(envf, envpf, main_drv, opp, policy, args.stochastic)(
                pp, keys[idx])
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
        run_dir = ck.parent if ck.name == "checkpoint" else ck
        if (run_dir / "metrics.csv").is_file():
            try:
                plots.plot_training_curves(run_dir / "metrics.csv", out / "training_curves.png")
                pictures.append({"training_curves": "training_curves.png"})
            except ValueError as e:
                print(f"note: no training curves: {e}", file=sys.stderr)
    total = time.perf_counter() - t_all
    first = [r for r in rows if r["label"] == drivers[0].label
             and r["opponent"] == args.opp_specs[0]]
    head = E.pool_rows(first)
    flag = any(r.get("nonfinite_actions_flag") for r in rows + est_rows)
    horizon = ("--max-time" if args.max_time is not None else
               "policy training (Config.max_time)" if policy is not None else "Config default")
    doc = {"checkpoint": str(ck) if ck else None,
           "policy_update": policy.update if policy else None, "episodes": args.episodes,
           "solo_episodes": args.solo_episodes, "max_time_s": head.get("max_time_s"),
           "horizon": horizon, "stochastic": args.stochastic,
           "action_std": policy.action_std if policy else None,
           "start_gap_m": list(args.start_gap), "seed": args.seed, "tracks": tracks,
           "opponents": args.opp_specs, "nonfinite_actions_flag": flag, "rows": rows,
           "closed_loop": est_rows, "pictures": pictures, "total_s": round(total, 1)}
    (out / "report.json").write_text(json.dumps(doc, indent=1, default=str))
    write_markdown(out / "report.md", doc)
    last = {k: head.get(k) for k in HEADLINE}
    last.update(driver=drivers[0].label, opponent=args.opp_specs[0], tracks=tracks,
                stochastic=args.stochastic, horizon=horizon,
                action_std=policy.action_std if policy else None,
                nonfinite_actions_flag=flag, report=str(out / "report.md"),
                total_s=round(total, 1),
                per_track=[{k: r.get(k) for k in ("track", "opponent", "label") + HEADLINE}
                           for r in rows])
    if est_rows:
        last["closed_loop"] = [{k: r.get(k) for k in ("track", "opponent", "opponent_state",
                                                      "overtake_success", "collision_rate",
                                                      "episodes", "nonfinite_actions_flag")}
                               for r in est_rows]
    if flag:
        print("WARNING: a driver produced non-finite actions (see nonfinite_actions_*)",
              file=sys.stderr)
    print(json.dumps(last))
    return 0


def write_markdown(path: Path, doc: dict) -> None:
    mode = "sampled (--stochastic)" if doc["stochastic"] else "deterministic (mean)"
    lines = ["# Evaluation report", "",
             f"- checkpoint: `{doc['checkpoint'] or 'none (baselines only)'}`"
             + (f" (update {doc['policy_update']})" if doc.get("policy_update") else ""),
             (f"- {doc['episodes']} race episodes per row, {doc['max_time_s']:g} s each "
              f"(horizon: {doc['horizon']}), opponent starts {doc['start_gap_m'][0]:g}-"
              f"{doc['start_gap_m'][1]:g} m ahead, seed {doc['seed']}; {mode} policy actions"),
             f"- solo and reference laps: {doc['solo_episodes']} episodes per track"]
    if doc.get("action_std"):
        lines.append("- learned action std (steer, speed): "
                     + ", ".join(f"{x:.3f}" for x in doc["action_std"]))
    if doc.get("nonfinite_actions_flag"):
        lines.append("- **WARNING: non-finite actions were produced** (column nonfinite)")
    lines += [f"- total time {doc['total_s']} s", "",
              "Definitions: the metric table in `jaxrace.eval.metrics` (README, Evaluation).", ""]
    pairs = list(dict.fromkeys((r["track"], r["opponent"]) for r in doc["rows"]))
    for t, o in pairs:
        here = [r for r in doc["rows"] if r["track"] == t and r["opponent"] == o]
        lines += [f"## {t} vs {o}", "", md_table(here), ""]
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
