"""Train a self-play PPO racing policy with a live progress bar, metrics and checkpoints.

    jaxrace-train --preset quick|cpu|gpu|test [--track NAME|PATH ...] [--out DIR]
                  [--set key=value ...] [--resume DIR] [--overwrite] [--eval EPISODES] [--fused]
                  [--log csv,tensorboard,wandb] [--config FILE] [--print-config]
                  [--eval-every CHUNKS] [--keep-last N] [--keep-best METRIC]
                  [--distributed ...] [--debug]

The host loop calls `train_chunk(state) -> (state, metrics)` for Config.chunk_updates updates at
a time. By default a chunk runs the rollout and the learning phase of each update as two
ahead-of-time compiled programs, timed apart (rollout_s / update_s are exact sums). With
--fused a chunk is ONE compiled lax.scan of all its updates (no host round trip per update) and
the phase split comes from a separate measurement at the end.

The run folder (jaxrace.train.runs): everything is checked first (config, tracks, checkpoint);
then the folder is claimed (an existing run is refused unless --resume or --overwrite; a lock
file keeps a second writer out) and config.json written. After each chunk one row per update is
appended to DIR/metrics.csv (and sent to TensorBoard / W&B with --log; jaxrace.train.logging),
the tqdm bar updated and DIR/checkpoint written (atomically; --keep-last / --keep-best keep
more in DIR/checkpoints/). DIR/curves.png is refreshed every --plot-every chunks, at the end
and on interrupt. With --eval EPISODES car 0 is evaluated at the end by the one evaluator
(jaxrace.eval.evaluate.evaluate_params) against a pure-pursuit car (--eval-speed m/s)
starting 2-8 m ahead; with --eval-every CHUNKS also every that many chunks (the same episodes
each time: rows in DIR/eval.csv and the scalars eval/<metric>), and --keep-best may then name an
evaluator metric (overtake_success, collision_rate, ...: jaxrace.eval.metrics.RANK_METRICS,
oriented as there). The LAST printed line is one JSON object (agent_steps_per_s, rollout_s,
update_s, final_return, checkpoint, planned_updates, ...).

Config.max_minutes > 0 sets a wall-clock budget (from the start, compile included): after
chunks 1, 3, 10, 30 and 100 (runs.BUDGET_REFITS) the script fits the number of updates to the
mean speed so far (never past num_updates) and anneals the LR to 0 there (the horizon is a
traced HyperParams leaf, saved in checkpoints; no recompile). The planned end is
saved in the checkpoint (planned_updates), so --resume stops there too.

--resume DIR continues from DIR/checkpoint bit-for-bit as an uninterrupted run with the same
seed would (only chunk_updates / num_updates / max_minutes may be changed with --set; a new
num_updates re-targets the LR anneal and the end to it; the budget is not re-applied).
Ctrl-C saves the last chunk's state (the running chunk is finished first; a second Ctrl-C
abandons it) and exits (code 130); a non-finite loss stops training, reports the update and
keeps the last good checkpoint (code 3). Project errors (bad config, map, CSV, checkpoint, a
run folder in use) print one line and exit 2; --debug shows their traceback.

Several hosts: --distributed (or JAX_COORDINATOR_ADDRESS in the environment) calls
jax.distributed.initialize before anything touches JAX (with --coordinator / --num-processes /
--process-id when given, else the cluster's auto-detection); every process runs this same
command with the same --out, and only process 0 claims the folder and writes logs and
checkpoints. Set num_devices to the global device count to train data-parallel over all hosts.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxrace.cli._errors import add_debug_flag, cli_main
from jaxrace.eval.metrics import RANK_METRICS
from jaxrace.train import checkpoint as ckpt
from jaxrace.train import runs
from jaxrace.train.config import (
    PRESETS,
    Config,
    ConfigError,
    enable_compilation_cache,
    parse_overrides,
)
from jaxrace.train.sweep import LOWER_IS_BETTER

LIVE_KEYS = ("return", "laps", "overtakes", "collisions_per_min")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jaxrace-train", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = ap.add_argument_group("configuration")
    g.add_argument("--preset", default=None, help=f"{' | '.join(PRESETS)} (quick when neither --preset nor --config is given)")
    g.add_argument("--config", default=None, metavar="FILE",
                   help="rerun from a saved config.json (or a run folder holding one); --set "
                        "and --track still apply")
    g.add_argument("--track", nargs="+", default=None, help="track names or map yaml paths")
    g.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="Config overrides, e.g. --set num_envs=128 lr=1e-4 hidden=64,64")
    g.add_argument("--print-config", action="store_true",
                   help="print the resolved Config as JSON and exit")
    g = ap.add_argument_group("run folder")
    g.add_argument("--out", default=None, help="run directory (default runs/<preset>-<time>)")
    g.add_argument("--resume", default=None, help="run directory (or checkpoint) to continue")
    g.add_argument("--init-from", default=None, metavar="RUN",
                   help="start a new run from the policy (params, observation statistics) of "
                        "RUN (a run directory or checkpoint); its config may differ (tracks, "
                        "opponent_state, ...) but not its network")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (its config, checkpoints, metrics)")
    g.add_argument("--max-updates", type=int, default=None,
                   help="stop (with a checkpoint) after this many updates in this invocation")
    g.add_argument("--keep-last", type=int, default=0, metavar="N",
                   help="also keep the N newest chunk checkpoints in DIR/checkpoints/")
    g.add_argument("--keep-best", default=None, metavar="METRIC",
                   help="keep DIR/checkpoints/best: the chunk with the best mean of this "
                        "training metric (e.g. pp_ahead, return, collisions: lower is better "
                        "for collision / crash / lap_time / loss metrics), or with --eval-every "
                        "the best periodic evaluation by this evaluator metric (e.g. "
                        "overtake_success)")
    g = ap.add_argument_group("logging")
    g.add_argument("--log", default="csv", metavar="BACKENDS",
                   help="comma-separated: csv (always on), tensorboard (DIR/tb), wandb "
                        "(DIR/wandb; WANDB_MODE=offline for no network)")
    g.add_argument("--plot-every", type=int, default=10, metavar="CHUNKS",
                   help="refresh DIR/curves.png every this many chunks (0: only at the end)")
    g.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    g.add_argument("--no-plot", action="store_true", help="no curves.png")
    g = ap.add_argument_group("evaluation and timing")
    g.add_argument("--eval", type=int, default=0, metavar="EPISODES",
                   help="evaluate vs a pure-pursuit car at the end (0: off)")
    g.add_argument("--eval-every", type=int, default=0, metavar="CHUNKS",
                   help="with --eval: also evaluate every this many chunks (DIR/eval.csv)")
    g.add_argument("--eval-time", type=float, default=None, help="s per eval episode")
    g.add_argument("--eval-speed", type=float, default=1.5, help="m/s of the eval opponent")
    g.add_argument("--fused", action="store_true",
                   help="run each chunk as ONE jitted scan of updates (rollout_s / update_s "
                        "then come from a separate measurement at the end)")
    g.add_argument("--no-timing", action="store_true",
                   help="with --fused: skip the end-of-run rollout/update measurement")
    g = ap.add_argument_group("several hosts")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize (auto-detects SLURM / Open MPI / TPU "
                        "unless the three options below are given)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordinator (env JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, default=None,
                   help="number of processes (env JAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, default=None,
                   help="this process's index (env JAX_PROCESS_ID)")
    add_debug_flag(ap)
    return ap


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def init_distributed(args) -> bool:
    """jax.distributed.initialize when asked (flag or environment); True if it was called."""
    env = os.environ
    coord = args.coordinator or env.get("JAX_COORDINATOR_ADDRESS")
    if not (args.distributed or coord):
        return False
    kw = {}
    if coord:
        kw["coordinator_address"] = coord
    n = args.num_processes if args.num_processes is not None else env.get("JAX_NUM_PROCESSES")
    i = args.process_id if args.process_id is not None else env.get("JAX_PROCESS_ID")
    if n is not None:
        kw["num_processes"] = int(n)
    if i is not None:
        kw["process_id"] = int(i)
    jax.distributed.initialize(**kw)
    return True


def _load_config_file(path: str) -> Config:
    p = Path(path)
    if p.is_dir():
        p = p / "config.json"
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"--config {p}: not a readable JSON config ({e})") from None
    if isinstance(d, dict) and "config" in d and "format_version" in d:
        d = d["config"]  # a checkpoint's meta.json
    if not isinstance(d, dict):
        raise ConfigError(f"--config {p}: expected a JSON object of Config fields")
    return Config.from_dict(d)


def build_config(args):
    """(Config, checkpoint dir to resume or None, its meta or None); raises ConfigError /
    CheckpointError."""
    over = parse_overrides(args.overrides)
    if args.resume and args.init_from:
        raise ConfigError("--resume continues a run, --init-from starts a new one from a "
                          "trained policy: give one of them")
    if args.resume:
        if args.config or args.preset:
            raise ConfigError("--resume takes its config from the checkpoint; drop --config / "
                              "--preset")
        cdir = _ckpt_dir(Path(args.resume))
        meta = ckpt.load_meta(cdir)
        bad = [k for k in over if k not in ckpt.RESUME_MUTABLE]
        if bad or args.track:
            raise ConfigError(f"on --resume only {ckpt.RESUME_MUTABLE} may be overridden, got "
                              f"{bad + (['track'] if args.track else [])}")
        return Config.from_dict(meta["config"]).replace(**over), cdir, meta
    if args.track:
        over["track"] = tuple(args.track)
    if args.config:
        if args.preset:
            raise ConfigError("give either --config or --preset, not both")
        return _load_config_file(args.config).replace(**over), None, None
    return Config.preset(args.preset or "quick", **over), None, None


def _ckpt_dir(p: Path) -> Path:
    return p if (p / ckpt.META_FILE).is_file() else p / "checkpoint"


def plot_curves(csv_path: Path, png_path: Path) -> Path | None:
    """curves.png of the metrics CSV (jaxrace.eval.plots.plot_training_curves)."""
    from jaxrace.eval.plots import plot_training_curves

    if not runs.read_rows(csv_path):
        return None
    return plot_training_curves(csv_path, png_path)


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
    new = ckpt.put_global(np.float32(updates), leaf.sharding)
    return state.replace(hparams=state.hparams.replace(anneal_updates=new))


def final_return(rows: list[dict]) -> float | None:
    vals = [float(r["return"]) for r in rows if r.get("return") not in (None, "", "nan")]
    vals = [v for v in vals if math.isfinite(v)]
    if not vals:
        return None
    tail = vals[-max(1, len(vals) // 10):]
    return float(np.mean(tail))


def _chunk_score(m: dict, metric: str) -> float | None:
    v = np.asarray(m[metric], np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


def _reserve_s(args) -> float:
    """Seconds a budgeted run keeps for its end (the last save and plot; the end-of-run
    evaluation with --eval)."""
    return 15.0 + (90.0 if args.eval else 0.0)


def _eval_score(ev: dict, metric: str) -> float | None:
    v = ev.get(metric)
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _periodic_eval(evaluate, cfg, params, norm, update, agent_steps, t_start, logger, bar):
    """One evaluation during training: its pooled metrics as an eval row (eval.csv, eval/*)."""
    t0 = time.perf_counter()
    ev = evaluate(cfg, params, norm)
    row = {"update": update, "agent_steps": update * agent_steps,
           "wall_s": round(time.perf_counter() - t_start, 3),
           "eval_s": round(time.perf_counter() - t0, 3)}
    row.update({k: float(ev[k]) for k in sorted(RANK_METRICS) if _eval_score(ev, k) is not None})
    if logger is not None:
        logger.write([row], group="eval")
    msg = (f"eval at update {update}: overtake_success {row.get('overtake_success', math.nan):.3f}"
           f", collision_rate {row.get('collision_rate', math.nan):.3f}")
    (bar.write if bar is not None else log)(msg)
    return ev


def _best_by_eval(args) -> bool:
    """Whether --keep-best ranks by the periodic evaluation (an evaluator metric)."""
    return bool(args.keep_best) and args.keep_best in RANK_METRICS and args.eval_every > 0


def _end_of_run_eval(args):
    """fn(cfg, params, obs_norm) -> the one evaluator's metrics, for --eval EPISODES."""
    from jaxrace.eval.evaluate import evaluate_params

    def run(cfg, params, obs_norm):
        return evaluate_params(cfg, params, obs_norm, episodes=args.eval,
                               opponent=f"pure_pursuit:{args.eval_speed:g}",
                               max_time=args.eval_time, seed=cfg.seed + 12345)

    return run


def into_same_dir(resume_dir: Path, out: Path) -> bool:
    """Whether a resume writes into the run folder it resumes from."""
    return out.resolve() == resume_dir.parent.resolve()


def _default_out(args, resume_dir) -> Path:
    if args.out:
        return Path(args.out)
    if resume_dir:
        return resume_dir.parent
    return Path("runs") / f"{args.preset or 'quick'}-{time.strftime('%Y%m%d-%H%M%S')}"


@cli_main
def main(argv=None) -> int:
    args = parse_args(argv)
    init_distributed(args)
    enable_compilation_cache()
    cfg, resume_dir, meta = build_config(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=1), flush=True)
        return 0
    if args.keep_last < 0:
        raise ConfigError(f"--keep-last must be >= 0, got {args.keep_last}")
    if args.eval_every < 0:
        raise ConfigError(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.eval_every and args.eval <= 0:
        raise ConfigError("--eval-every needs --eval EPISODES (the episodes of each evaluation)")
    if args.keep_best in RANK_METRICS and not args.eval_every:
        raise ConfigError(f"--keep-best {args.keep_best} is an evaluator metric: it needs "
                          f"--eval EPISODES --eval-every CHUNKS")
    from jaxrace.train.logging import MetricsLogger, parse_backends

    backends = parse_backends(args.log)
    out = _default_out(args, resume_dir)
    writer = runs.is_writer()
    into_same = resume_dir is not None and into_same_dir(resume_dir, out)
    # checks first: the folder, the tracks, the checkpoint; nothing is written before they pass
    if writer:
        runs.RunLock(out).check()
        if runs.has_run(out) and not (into_same or args.overwrite):
            runs.claim(out, resume=False, overwrite=False)  # raises RunError naming the fix
    from jaxrace.tracks.registry import load_trackset
    from jaxrace.train.ppo import PPO

    evaluate = _end_of_run_eval(args) if args.eval else None
    tracks, track_data = load_trackset(list(cfg.track))
    ppo = PPO(cfg, None if cfg.uses_track_pool else tracks)  # a pool loads its own
    t_start = time.perf_counter()
    runs.barrier("start")
    if resume_dir:
        state, meta = ckpt.restore(resume_dir, ppo)
        log(f"resumed {resume_dir} at update {meta['update']}")
    else:
        state = jax.jit(ppo.init)(jax.random.PRNGKey(cfg.seed))
        if args.init_from:
            state, src_meta = ckpt.warm_start(state, _ckpt_dir(Path(args.init_from)))
            sh = ppo.state_shardings()
            state = ckpt.put_global(state, sh) if sh is not None else state
            log(f"policy initialised from {args.init_from} (its update {src_meta['update']})")
    done = int(ckpt.host_copy(state.update))
    # the planned end: the saved one on resume (a budgeted run's fitted end), unless num_updates
    # was changed, which re-targets the anneal and the end
    planned = cfg.num_updates
    if resume_dir:
        saved_n = meta["config"]["num_updates"]
        if cfg.num_updates != saved_n:
            state = _set_horizon(state, cfg.num_updates)
        else:
            planned = int(meta.get("planned_updates",
                                   round(float(ckpt.host_copy(state.hparams.anneal_updates)))))
    if args.keep_best and not _best_by_eval(args):
        names = jax.eval_shape(lambda s: ppo.train_chunk(s, 1), state)[1]
        if args.keep_best not in names:
            raise ConfigError(f"--keep-best {args.keep_best!r} is neither a training metric "
                              f"({', '.join(sorted(names))}) nor, with --eval-every, an "
                              f"evaluator metric ({', '.join(sorted(RANK_METRICS))})")
    lock = runs.claim(out, resume=into_same, overwrite=args.overwrite) if writer else None
    logger = None
    try:
        csv_path, ck_path = out / "metrics.csv", out / "checkpoint"
        if writer:
            runs.write_config(out, cfg)
            if resume_dir:
                for name in ("metrics.csv", "eval.csv"):
                    src, dst = resume_dir.parent / name, out / name
                    if not into_same and src.is_file():
                        dst.write_text(src.read_text())
                    if dst.is_file():
                        runs.truncate_rows(dst, meta["update"])
            logger = MetricsLogger(out, backends, config=cfg, resume_update=done,
                                   agent_steps_per_update=cfg.agent_steps_per_update)
        return _train(args, cfg, ppo, tracks, track_data, state, done, planned, resume_dir, out,
                      csv_path, ck_path, logger, writer, t_start, evaluate)
    finally:
        if logger is not None:
            logger.close()
        if lock is not None:
            lock.release()


def _train(args, cfg, ppo, tracks, track_data, state, done, planned, resume_dir, out, csv_path,
           ck_path, logger, writer, t_start, evaluate) -> int:
    agent_steps = cfg.agent_steps_per_update
    origin = args.preset or ("resumed" if resume_dir else "from --config" if args.config
                             else "quick")
    log(f"config {origin}: {cfg.num_envs} envs x {cfg.num_agents} cars x "
        f"{cfg.num_steps} steps, {planned} updates, env split (scripted, pool, self) per device "
        f"{cfg.env_split()}, devices {cfg.num_devices}, processes {jax.process_count()}")

    t0 = time.perf_counter()
    phase_s = {"rollout": 0.0, "learn": 0.0}
    late_compile_s = [0.0]
    if args.fused:  # one program of k updates per call
        chunk_jit = jax.jit(ppo.train_chunk, static_argnums=1)
        compiled = {}
        k0 = min(cfg.chunk_updates, max(planned - done, 1))
        compiled[k0] = chunk_jit.lower(state, k0).compile()

        def run_chunk(state, k):
            if k not in compiled:  # e.g. a shorter last chunk; its compile is not run time
                t_c = time.perf_counter()
                compiled[k] = chunk_jit.lower(state, k).compile()
                late_compile_s[0] += time.perf_counter() - t_c
            new, m = compiled[k](state)
            return new, ckpt.host_copy(m)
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
            return state, jax.tree.map(lambda *x: np.stack(x), *ckpt.host_copy(ms))
    compile_s = time.perf_counter() - t0
    log(f"compiled in {compile_s:.1f} s")
    runs.barrier("compiled")  # all processes meet before the first collective

    done0 = done
    stop_at = planned if args.max_updates is None else min(planned, done0 + args.max_updates)
    bar = None
    if not args.no_progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=planned, initial=done, unit="upd", dynamic_ncols=True, file=sys.stderr)
    run_s, interrupted, nonfinite, last = 0.0, False, None, {}
    rows_all: list[dict] = []
    saved_phase = dict(phase_s)
    chunks_done = 0
    plot_png = None if args.no_plot else out / "curves.png"
    # First Ctrl-C: finish the running chunk, save, exit. A second one aborts that chunk.
    stop = {"requested": False}

    def on_sigint(signum, frame):
        if stop["requested"]:
            raise KeyboardInterrupt
        stop["requested"] = True
        log("\nCtrl-C: stopping after the current chunk (Ctrl-C again to stop now)")

    saved = [False]  # the same in every process (a save is a collective)

    def save(extra=None):
        saved[0] = True
        ckpt.save_checkpoint(ck_path, state, cfg, {"planned_updates": planned,
                                                   "wall_s": time.perf_counter() - t_start,
                                                   **(extra or {})})

    def refresh_plot():
        if writer and plot_png is not None:
            try:
                plot_curves(csv_path, plot_png)
            except (OSError, ValueError, RuntimeError) as e:
                log(f"plot failed: {e}")

    budget = cfg.max_minutes * 60.0 if (cfg.max_minutes > 0 and not resume_dir) else 0.0
    prev_handler = signal.signal(signal.SIGINT, on_sigint)
    t_loop = time.perf_counter()
    try:
        while done < stop_at and not stop["requested"]:
            k = min(cfg.chunk_updates, stop_at - done)
            t0 = time.perf_counter()
            saved_phase = dict(phase_s)
            c0 = late_compile_s[0]
            new_state, m = run_chunk(state, k)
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
            if logger is not None:
                logger.write(rows)
            run_s += dt
            state, done = new_state, done + k
            state = ppo.refresh_tracks(state)  # pool mode: the next track subset
            rows_all += rows
            chunks_done += 1
            if budget and chunks_done in runs.BUDGET_REFITS:  # the horizon from the speed
                now = time.perf_counter()  # per update: everything the loop did (evals too)
                fit = runs.budget_stop(budget, now - t_start, (now - t_loop) / len(rows_all),
                                       done, cfg.num_updates, _reserve_s(args))
                if jax.process_count() > 1:  # every process must stop at the same update
                    from jax.experimental import multihost_utils

                    fit = int(multihost_utils.broadcast_one_to_all(np.int32(fit)))
                if fit != planned:
                    planned = fit
                    stop_at = planned if args.max_updates is None else min(
                        planned, done0 + args.max_updates)
                    state = _set_horizon(state, planned)
                    log(f"\nmax_minutes={cfg.max_minutes}: training ends (LR annealed) at update "
                        f"{planned}")
                    if bar is not None:
                        bar.total = planned
            save()
            ev = None
            if evaluate is not None and args.eval_every and chunks_done % args.eval_every == 0:
                params, norm = ckpt.host_copy((state.params, state.obs_norm))  # every process
                if writer:
                    ev = _periodic_eval(evaluate, cfg, params, norm, done, agent_steps,
                                        t_start, logger, bar)
            if writer and (args.keep_last or args.keep_best):
                if _best_by_eval(args):
                    score = None if ev is None else _eval_score(ev, args.keep_best)
                    higher = RANK_METRICS[args.keep_best] > 0
                else:
                    score = _chunk_score(m, args.keep_best) if args.keep_best else None
                    higher = args.keep_best not in LOWER_IS_BETTER
                ckpt.keep_checkpoints(ck_path, args.keep_last, score, args.keep_best,
                                      higher_is_better=higher)
            if args.plot_every and chunks_done % args.plot_every == 0:
                refresh_plot()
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
                                col_min=f"{last.get('collisions_per_min', float('nan')):.2f}")
    except KeyboardInterrupt:
        stop["requested"] = True
        phase_s.update(saved_phase)
    finally:
        signal.signal(signal.SIGINT, prev_handler)
    if stop["requested"] and nonfinite is None and done < stop_at:
        interrupted = True
        done = int(ckpt.host_copy(state.update))
        rows_all = [r for r in rows_all if r["update"] <= done]
        if bar is not None:
            bar.close()
            bar = None
        log(f"interrupted: saving the state after update {done}")
        save({"interrupted": True})
    if bar is not None:
        bar.close()
    if not saved[0] and not (resume_dir and into_same_dir(resume_dir, out)):
        save()  # e.g. non-finite in the very first chunk
    result = {
        "preset": args.preset, "updates": done, "agent_steps": done * agent_steps,
        "planned_updates": planned,
        "agent_steps_per_s": None, "rollout_s": None, "update_s": None,
        "train_run_s": round(run_s, 3), "compile_s": round(compile_s + late_compile_s[0], 3),
        "final_return": None, "checkpoint": str(ck_path), "metrics_csv": str(csv_path),
        "interrupted": interrupted, "nonfinite_update": nonfinite,
        "processes": jax.process_count(),
    }
    n_run = len(rows_all)
    if n_run and run_s > 0:
        result["agent_steps_per_s"] = round(n_run * agent_steps / run_s, 1)
    if csv_path.is_file():
        result["final_return"] = final_return(runs.read_rows(csv_path))
        for key in ("ahead", "pp_ahead", "collisions", "collisions_per_min", "laps",
                    "lap_time"):
            tail = [r[key] for r in rows_all[-max(1, n_run // 10):] if key in r]
            vals = [v for v in tail if math.isfinite(v)]
            if vals:
                result[f"final_{key}"] = round(float(np.mean(vals)), 4)
        refresh_plot()  # also on interrupt
        if plot_png is not None and plot_png.is_file():
            result["plot"] = str(plot_png)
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
    if evaluate is not None and not interrupted and nonfinite is None and writer:
        params, norm = ckpt.host_copy((state.params, state.obs_norm))
        result["eval"] = evaluate(cfg, params, norm)
    result["wall_s"] = round(time.perf_counter() - t_start, 3)
    print(json.dumps(result), flush=True)
    if interrupted:
        return 130
    return 3 if nonfinite is not None else 0


if __name__ == "__main__":
    sys.exit(main())
