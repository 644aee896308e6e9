"""Generate a closed racing track: map PNG + yaml, centerline CSV, raceline CSV, preview PNG.

    python scripts/make_track.py --seed S --width W --length L [--varying-width] \
        [--width-min A --width-max B] [--shape random|stadium --outer-size X Y] --out DIR [--name NAME]

Writes DIR/NAME_map.yaml, DIR/NAME_map.png (white track on black, 0.05 m/px),
DIR/NAME_centerline.csv (true widths), DIR/NAME_raceline.csv (minimum curvature, speed profile
with the f1tenth_racetracks limits unless given) and DIR/NAME_preview.png. Deterministic for a
seed. The last line printed is one JSON object describing the track.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    from jaxrace.tracks.generator import TrackGenError, generate_track, write_track_files
    from jaxrace.tracks.raceline import RacelineError, VehicleLimits

    d = VehicleLimits()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--width", type=float, default=2.2, help="track width [m] (mean with --varying-width)")
    ap.add_argument("--length", type=float, default=90.0, help="centerline length [m] (random shape)")
    ap.add_argument("--varying-width", action="store_true")
    ap.add_argument("--width-min", type=float, default=None, help="[m], with --varying-width")
    ap.add_argument("--width-max", type=float, default=None, help="[m], with --varying-width")
    ap.add_argument("--shape", choices=("random", "stadium"), default="random")
    ap.add_argument("--outer-size", type=float, nargs=2, default=(7.0, 3.0), metavar=("X", "Y"),
                    help="stadium outer wall size [m]")
    ap.add_argument("--n-ctrl", type=int, default=None, help="control points of the random shape")
    ap.add_argument("--resolution", type=float, default=0.05, help="map resolution [m/px]")
    ap.add_argument("--map-margin", type=float, default=0.3, help="occupied border around the walls [m]")
    ap.add_argument("--v-max", type=float, default=d.v_max)
    ap.add_argument("--ax-max", type=float, default=d.ax_max)
    ap.add_argument("--ay-max", type=float, default=d.ay_max)
    ap.add_argument("--a-brake-max", type=float, default=d.a_brake_max)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--name", default=None, help="file prefix (default: the --out folder's name)")
    ap.add_argument("--no-preview", action="store_true")
    args = ap.parse_args(argv)
    name = args.name or args.out.resolve().name
    try:
        wr = None
        if args.varying_width and (args.width_min is not None or args.width_max is not None):
            wr = (args.width_min if args.width_min is not None else 0.6 * args.width,
                  args.width_max if args.width_max is not None else 1.4 * args.width)
        tr = generate_track(args.seed, length=args.length, width=args.width, varying_width=args.varying_width,
                            width_range=wr, shape=args.shape, outer_size=tuple(args.outer_size),
                            n_ctrl=args.n_ctrl)
        limits = VehicleLimits(v_max=args.v_max, ay_max=args.ay_max, ax_max=args.ax_max,
                               a_brake_max=args.a_brake_max)
        summary = write_track_files(args.out, name, tr, resolution=args.resolution, margin=args.map_margin,
                                    limits=limits, preview=not args.no_preview)
    except (TrackGenError, RacelineError, ValueError) as e:
        print(f"make_track: error: {e}", file=sys.stderr)
        return 2
    summary["params"] = tr.params
    print(f"track {name}: {summary['centerline_length_m']:.1f} m, width {summary['width_min_m']:.2f}-"
          f"{summary['width_max_m']:.2f} m, lap {summary['lap_time_s']:.2f} s -> {args.out}")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
