"""Sweep tunable scalars x seeds in ONE compiled program and write a results table and curves.

    python scripts/sweep.py --config quick --grid lr=1e-4,3e-4 ent=0,0.01 --seeds 4 --out DIR
                            [--track NAME|PATH ...] [--set key=value ...]

Grid keys (jaxrace.config.SWEEP_KEYS): lr, ent (ent_coef), clip (clip_eps), vf (vf_coef),
lambda (gae_lambda), gamma, rew_<term> / rew.<term> (reward weights: velocity, progress,
overtake, raceline, collision, heading, smooth). Writes DIR/results.csv (one row per setting:
seed mean / std of the final return, ahead rate, collisions, laps, reward), DIR/results.json
(plus per-run finals and the learning curves) and DIR/curve_<i>_<setting>.png; the last line
printed is one JSON object with the paths, the best setting and the wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from jaxrace.train.config import Config, ConfigError, enable_compilation_cache, parse_overrides
from jaxrace.train.sweep import grid_settings, parse_grid, run_sweep, summarize, write_results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="quick", help="preset name (quick | cpu | gpu | test)")
    ap.add_argument("--grid", nargs="+", default=[], metavar="KEY=V1,V2")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--track", nargs="+", default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    t0 = time.perf_counter()
    try:
        over = parse_overrides(args.overrides)
        if args.track:
            over["track"] = tuple(args.track)
        cfg = Config.preset(args.config, **over)
        settings = grid_settings(parse_grid(args.grid))
        for st in settings:  # validate every setting before compiling
            cfg.replace(**st)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res = run_sweep(cfg, settings, args.seeds, progress=not args.no_progress)
    paths = write_results(args.out, res)
    rows, _ = summarize(res)
    finite = [r for r in rows if math.isfinite(r.get("final_return_mean", math.nan))]
    best = max(finite, key=lambda r: r["final_return_mean"]) if finite else None
    print(json.dumps({"runs": len(settings) * args.seeds, "settings": len(settings),
                      "seeds": args.seeds, "best": best, **paths,
                      "wall_s": round(time.perf_counter() - t0, 2)}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
