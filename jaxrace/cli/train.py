"""Train a self-play PPO racing policy with a live progress bar, CSV metrics and checkpoints.

    python scripts/train.py --preset quick|cpu|gpu [--track NAME|PATH ...] [--out DIR]
                            [--set key=value ...] [--resume DIR] [--eval EPISODES] [--fused]

The host loop calls `train_chunk(state) -> (state, metrics)` for Config.chunk_updates updates at
a time. By default a chunk runs the rollout and the learning phase of each update as two
ahead-of-time compiled programs, timed apart (rollout_s / update_s are exact sums). With
--fused a chunk is ONE compiled lax.scan of all its updates (no host round trip per update) and
the phase split comes from a separate measurement at the end. After each chunk the script
appends one CSV row per update to DIR/metrics.csv, updates the tqdm bar and writes
DIR/checkpoint (atomically). At the end it writes DIR/curves.png, optionally evaluates car 0
against a 1.5 m/s pure-pursuit car starting 2-8 m ahead, and prints as its LAST line one JSON
object (agent_steps_per_s, rollout_s, update_s, final_return, checkpoint, ...).

Config.max_minutes > 0 sets a wall-clock budget (from the start, compile included): after the
first chunk the script fixes the number of updates that fit and anneals the LR to 0 there (the
horizon is a traced HyperParams leaf, saved in checkpoints; no recompile).

--resume DIR continues from DIR/checkpoint bit-for-bit as an uninterrupted run with the same
seed would (only chunk_updates / num_updates / max_minutes may be changed with --set; a larger
num_updates re-targets the LR anneal to the new end; the budget is not re-applied). Ctrl-C saves the last
chunk's state (the running chunk is finished first; a second Ctrl-C abandons it) and exits
(code 130); a non-finite loss stops training, reports the
update and keeps the last good checkpoint (code 3).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxrace.train import checkpoint as ckpt
from jaxrace.train.config import Config, ConfigError, enable_compilation_cache, parse_overrides

LIVE_KEYS = ("return", "laps", "overtakes", "collisions")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="quick", help="quick | cpu | gpu | test")
    ap.add_argument("--track", nargs="+", default=None, help="track names or map yaml paths")
    ap.add_argument("--out", default=None, help="run directory (default runs/<preset>-<time>)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="Config overrides, e.g. --set num_envs=128 lr=1e-4 hidden=64,64")
    ap.add_argument("--resume", default=None, help="run directory (or checkpoint) to continue")
    ap.add_argument("--eval", type=int, default=0, metavar="EPISODES",
                    help="evaluate vs a pure-pursuit car at the end (0: off)")
    ap.add_argument("--eval-time", type=float, default=None, help="s per eval episode")
    ap.add_argument("--eval-speed", type=float, default=1.5, help="m/s of the eval opponent")
    ap.add_argument("--fused", action="store_true",
                    help="run each chunk as ONE jitted scan of updates (rollout_s / update_s "
                         "then come from a separate measurement at the end)")
    ap.add_argument("--no-timing", action="store_true",
                    help="with --fused: skip the end-of-run rollout/update measurement")
    ap.add_argument("--max-updates", type=int, default=None,
                    help="stop (with a checkpoint) after this many updates in this invocation")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    ap.add_argument("--no-plot", action="store_true")
    return ap.parse_args(argv)


def build_config(args):
    over = parse_overrides(args.overrides)
    if args.resume:
        cdir = _ckpt_dir(Path(args.resume))
        meta = ckpt.load_meta(cdir)
        bad = [k for k in over if k not in ckpt.RESUME_MUTABLE]
        if bad or args.track:
            raise ConfigError(f"on --resume only {ckpt.RESUME_MUTABLE} may be overridden, got "
                              f"{bad + (['track'] if args.track else [])}")
        return Config.from_dict(meta["config"]).replace(**over), cdir
    if args.track:
        over["track"] = tuple(args.track)
    return Config.preset(args.preset, **over), None


def _ckpt_dir(p: Path) -> Path:
    return p if (p / ckpt.META_FILE).is_file() else p / "checkpoint"


def write_rows(path: Path, rows: list[dict], keep_until: int | None = None):
    """Append metric rows to a CSV (rewritten atomically; rows past keep_until dropped)."""
    old = []
    if path.is_file() and path.stat().st_size:
        with path.open() as f:
            old = list(csv.DictReader(f))
    if keep_until is not None:
        old = [r for r in old if int(r["update"]) <= keep_until]
    cols = list(dict.fromkeys([k for r in old[:1] + rows for k in r]))
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(old + rows)
    os.replace(tmp, path)


def plot_curves(csv_path: Path, png_path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    x = np.array([float(r["agent_steps"]) for r in rows])
    panels = [("return", "episode return (car 0)"), ("laps", "laps / episode"),
              (("ahead", "pp_ahead"), "ends ahead (all / vs scripted)"),
              (("collisions", "crash", "pp_collisions"), "collision rate"),
              ("overtakes", "overtakes / episode"), (("entropy",), "policy entropy"),
              (("v_loss",), "value loss"), (("approx_kl", "clip_frac"), "KL / clip fraction")]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, (keys, title) in zip(axes.flat, panels):
        for k in (keys,) if isinstance(keys, str) else keys:
            if k not in rows[0]:
                continue
            y = np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
            ok = np.isfinite(y)
            if ok.any():
                ax.plot(x[ok], y[ok], lw=0.8, alpha=0.4)
                win = max(1, len(y) // 30)
                ys = np.convolve(np.where(ok, y, 0), np.ones(win), "same") / np.maximum(
                    np.convolve(ok.astype(float), np.ones(win), "same"), 1)
                ax.plot(x, ys, label=k)
        ax.set_title(title)
        ax.set_xlabel("agent steps")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def measure_phases(ppo, state, reps: int = 3) -> dict:
    """Seconds per update of the rollout and of learning, separately jitted (copies the state)."""
    ro, le = ppo.timing_fns()
    ro, le = jax.jit(ro), jax.jit(le)
    mid = jax.block_until_ready(ro(state))
    jax.block_until_ready(le(*mid))
    t0 = time.perf_counter()
    for _ in range(reps):
        mid = jax.block_until_ready(ro(state))
    t_ro = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(le(*mid))
    t_le = (time.perf_counter() - t0) / reps
    return {"rollout_per_update_s": t_ro, "learn_per_update_s": t_le}


def _set_horizon(state, updates: int):
    """The state with its LR-anneal horizon (a traced HyperParams leaf) set to `updates`."""
    leaf = state.hparams.anneal_updates
    new = jax.device_put(np.float32(updates), leaf.sharding)
    return state.replace(hparams=state.hparams.replace(anneal_updates=new))


def final_return(rows: list[dict]) -> float | None:
    vals = [float(r["return"]) for r in rows if r.get("return") not in (None, "", "nan")]
    vals = [v for v in vals if math.isfinite(v)]
    if not vals:
        return None
    tail = vals[-max(1, len(vals) // 10):]
    return float(np.mean(tail))


def main(argv=None) -> int:
    args = parse_args(argv)
    enable_compilation_cache()
    try:
        cfg, resume_dir = build_config(args)
    except (ConfigError, ckpt.CheckpointError) as e:
        log(f"error: {e}")
        return 2
    from jaxrace.tracks.registry import load_trackset
    from jaxrace.train.ppo import PPO, make_evaluate, summarize_eval

    out = Path(args.out) if args.out else (
        resume_dir.parent if resume_dir else Path("runs") / f"{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    tracks, track_data = load_trackset(list(cfg.track))
    ppo = PPO(cfg, tracks)
    csv_path, ck_path = out / "metrics.csv", out / "checkpoint"
    t_start = time.perf_counter()
    if resume_dir:
        state, meta = ckpt.restore(resume_dir, ppo)
        log(f"resumed {resume_dir} at update {meta['update']}")
        if resume_dir.parent != out and (resume_dir.parent / "metrics.csv").is_file():
            csv_path.write_text((resume_dir.parent / "metrics.csv").read_text())
        write_rows(csv_path, [], keep_until=meta["update"])
        if cfg.num_updates != meta["config"]["num_updates"]:  # extended: anneal to the new end
            state = _set_horizon(state, cfg.num_updates)
    else:
        state = jax.jit(ppo.init)(jax.random.PRNGKey(cfg.seed))
        if csv_path.exists():
            csv_path.unlink()
    done = int(np.asarray(state.update))
    agent_steps = cfg.agent_steps_per_update
    log(f"config {args.preset}: {cfg.num_envs} envs x {cfg.num_agents} cars x {cfg.num_steps} "
        f"steps, {cfg.num_updates} updates, env split (scripted, pool, self) per device "
        f"{cfg.env_split()}, devices {cfg.num_devices}")

    t0 = time.perf_counter()
    phase_s = {"rollout": 0.0, "learn": 0.0}
    late_compile_s = [0.0]
    if args.fused:  # one program of k updates per call
        chunk_jit = jax.jit(ppo.train_chunk, static_argnums=1)
        compiled = {}
        k0 = min(cfg.chunk_updates, max(cfg.num_updates - done, 1))
        compiled[k0] = chunk_jit.lower(state, k0).compile()

        def run_chunk(state, k):
            if k not in compiled:  # e.g. a shorter last chunk; its compile is not run time
                t_c = time.perf_counter()
                compiled[k] = chunk_jit.lower(state, k).compile()
                late_compile_s[0] += time.perf_counter() - t_c
            return compiled[k](state)
    else:  # rollout and learning as two programs, timed apart, k of each per chunk
        ro, le = ppo.timing_fns()
        ro_c = jax.jit(ro).lower(state).compile()
        le_c = jax.jit(le).lower(*jax.eval_shape(ro, state)).compile()

        def run_chunk(state, k):
            ms = []
            for _ in range(k):
                t_a = time.perf_counter()
                mid = jax.block_until_ready(ro_c(state))
                t_b = time.perf_counter()
                state, m = jax.block_until_ready(le_c(*mid))
                phase_s["rollout"] += t_b - t_a
                phase_s["learn"] += time.perf_counter() - t_b
                ms.append(m)
            return state, jax.tree.map(lambda *x: np.stack(x), *jax.device_get(ms))
    compile_s = time.perf_counter() - t0
    log(f"compiled in {compile_s:.1f} s")

    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.num_updates, initial=done, unit="upd", dynamic_ncols=True,
                   file=sys.stderr)
    run_s, interrupted, nonfinite, last = 0.0, False, None, {}
    rows_all: list[dict] = []
    saved_phase = dict(phase_s)
    stop_at = cfg.num_updates if args.max_updates is None else min(
        cfg.num_updates, done + args.max_updates)
    # First Ctrl-C: finish the running chunk, save, exit. A second one aborts that chunk.
    stop = {"requested": False}

    def on_sigint(signum, frame):
        if stop["requested"]:
            raise KeyboardInterrupt
        stop["requested"] = True
        log("\nCtrl-C: stopping after the current chunk (Ctrl-C again to stop now)")

    budget = cfg.max_minutes * 60.0 if (cfg.max_minutes > 0 and not resume_dir) else 0.0
    prev_handler = signal.signal(signal.SIGINT, on_sigint)
    try:
        while done < stop_at and not stop["requested"]:
            k = min(cfg.chunk_updates, stop_at - done)
            t0 = time.perf_counter()
            saved_phase = dict(phase_s)
            c0 = late_compile_s[0]
            new_state, m = run_chunk(state, k)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0 - (late_compile_s[0] - c0)
            bad = ~(np.isfinite(m["loss"]) & np.isfinite(m["grad_norm"]))
            if bad.any():
                nonfinite = done + int(np.argmax(bad)) + 1
                log(f"\nnon-finite loss at update {nonfinite}; stopping, last good checkpoint "
                    f"is at update {done}")
                phase_s.update(saved_phase)
                break
            rows = []
            for i in range(k):
                u = done + i + 1
                row = {"update": u, "agent_steps": u * agent_steps,
                       "wall_s": round(time.perf_counter() - t_start, 3)}
                row.update({key: float(v[i]) for key, v in m.items()})
                rows.append(row)
            write_rows(csv_path, rows)
            run_s += dt
            state, done = new_state, done + k
            rows_all += rows
            if budget and len(rows_all) == k:  # fix the horizon from the measured speed
                left = budget - (time.perf_counter() - t_start) - (90.0 if args.eval else 15.0)
                fit = done + max(int(left / (dt / k)), 0)
                if fit < stop_at:
                    stop_at = fit
                    state = _set_horizon(state, stop_at)
                    log(f"\nmax_minutes={cfg.max_minutes}: training ends (LR annealed) at update "
                        f"{stop_at}")
                    if bar is not None:
                        bar.total = stop_at
            ckpt.save_checkpoint(ck_path, state, cfg, {"wall_s": time.perf_counter() - t_start})
            for key in LIVE_KEYS:
                vals = m[key][np.isfinite(m[key])]
                if vals.size:
                    last[key] = float(vals.mean())
            if bar is not None:
                bar.update(k)
                bar.set_postfix(steps=f"{done * agent_steps:.3g}",
                                sps=f"{k * agent_steps / dt:.0f}",
                                ret=f"{last.get('return', float('nan')):.1f}",
                                laps=f"{last.get('laps', float('nan')):.2f}",
                                ovt=f"{last.get('overtakes', float('nan')):.2f}",
                                col=f"{last.get('collisions', float('nan')):.2f}")
    except KeyboardInterrupt:
        stop["requested"] = True
        phase_s.update(saved_phase)
    finally:
        signal.signal(signal.SIGINT, prev_handler)
    if stop["requested"] and nonfinite is None and done < stop_at:
        interrupted = True
        done = int(np.asarray(state.update))
        rows_all = [r for r in rows_all if r["update"] <= done]
        if bar is not None:
            bar.close()
            bar = None
        log(f"interrupted: saving the state after update {done}")
        ckpt.save_checkpoint(ck_path, state, cfg, {"interrupted": True})
    if bar is not None:
        bar.close()
    if not ck_path.exists():  # e.g. non-finite in the very first chunk
        ckpt.save_checkpoint(ck_path, state, cfg)
    result = {
        "preset": args.preset, "updates": done, "agent_steps": done * agent_steps,
        "agent_steps_per_s": None, "rollout_s": None, "update_s": None,
        "train_run_s": round(run_s, 3), "compile_s": round(compile_s + late_compile_s[0], 3),
        "final_return": None, "checkpoint": str(ck_path), "metrics_csv": str(csv_path),
        "interrupted": interrupted, "nonfinite_update": nonfinite,
    }
    n_run = len(rows_all)
    if n_run and run_s > 0:
        result["agent_steps_per_s"] = round(n_run * agent_steps / run_s, 1)
    if csv_path.is_file():
        with csv_path.open() as f:
            result["final_return"] = final_return(list(csv.DictReader(f)))
        for key in ("ahead", "pp_ahead", "collisions", "laps", "lap_time"):
            tail = [r[key] for r in rows_all[-max(1, n_run // 10):] if key in r]
            vals = [v for v in tail if math.isfinite(v)]
            if vals:
                result[f"final_{key}"] = round(float(np.mean(vals)), 4)
        if not args.no_plot and not interrupted:
            try:
                plot_curves(csv_path, out / "curves.png")
                result["plot"] = str(out / "curves.png")
            except Exception as e:
                log(f"plot failed: {e}")
    if not args.fused and n_run:
        result["rollout_s"] = round(phase_s["rollout"], 3)
        result["update_s"] = round(phase_s["learn"], 3)
    elif not interrupted and nonfinite is None and not args.no_timing and n_run:
        ph = measure_phases(ppo, state)
        frac = ph["rollout_per_update_s"] / (ph["rollout_per_update_s"]
                                             + ph["learn_per_update_s"])
        result["rollout_s"] = round(run_s * frac, 3)
        result["update_s"] = round(run_s * (1 - frac), 3)
        result.update({k: round(v, 5) for k, v in ph.items()})
    if args.eval and not interrupted and nonfinite is None:
        ev = make_evaluate(cfg, tracks, num_envs=args.eval, max_time=args.eval_time,
                           opp_speed=args.eval_speed)
        rec = jax.jit(ev)(state.params, state.obs_norm, jax.random.PRNGKey(cfg.seed + 12345))
        result["eval"] = summarize_eval(jax.device_get(rec),
                                        track_data[0].lap_time_at_cap(cfg.speed_max))
    result["wall_s"] = round(time.perf_counter() - t_start, 3)
    print(json.dumps(result), flush=True)
    if interrupted:
        return 130
    return 3 if nonfinite is not None else 0


if __name__ == "__main__":
    sys.exit(main())
