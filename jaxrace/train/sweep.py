"""Hyperparameter sweeps in ONE compiled program: vmap of the trainer over settings x seeds.

    grid = parse_grid(["lr=1e-4,3e-4", "ent=0,0.01"])      # -> {"lr": [...], "ent_coef": [...]}
    settings = grid_settings(grid)                          # cartesian product, list of dicts
    res = run_sweep(cfg, settings, num_seeds=4)             # metrics (S, seeds, updates)
    write_results("out/", res)                              # results.csv / .json, curve PNGs

Only HyperParams leaves can be swept (learning rate, entropy / clip / value coefficients, GAE
lambda, discount and reward weights; see jaxrace.config.SWEEP_KEYS): they are traced scalars,
so every run of the batch shares one compiled program. Each setting uses the same seeds
(cfg.seed + 0..num_seeds-1), so settings are compared on common random numbers. LR annealing
works under a vmapped lr because the schedule is a unit-LR optax transform multiplied by the
traced lr. Static fields (num_envs, network size, ...) need separate runs.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.train.config import SWEEP_KEYS, Config, ConfigError, HyperParams

__all__ = [
    "SweepResult",
    "grid_settings",
    "hparams_for",
    "parse_grid",
    "run_sweep",
    "summarize",
    "write_results",
]


def parse_grid(items) -> dict[str, list[float]]:
    """["lr=1e-4,3e-4", "ent=0,0.01"] -> {"lr": [1e-4, 3e-4], "ent_coef": [0.0, 0.01]}."""
    grid: dict[str, list[float]] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"grid item {item!r} must look like key=v1,v2,...")
        k, vals = item.split("=", 1)
        k = k.strip()
        if k not in SWEEP_KEYS:
            raise ConfigError(f"cannot sweep {k!r}: only HyperParams scalars can be vmapped; "
                              f"choose from {sorted(SWEEP_KEYS)}")
        field = SWEEP_KEYS[k]
        if field in grid:
            raise ConfigError(f"{k!r} given twice in the grid")
        try:
            grid[field] = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"grid values for {k!r} must be numbers, got {vals!r}") from None
        if not grid[field]:
            raise ConfigError(f"grid item {item!r} has no values")
    return grid


def grid_settings(grid: dict[str, list[float]]) -> list[dict[str, float]]:
    """Cartesian product of the grid, in order (last key fastest)."""
    if not grid:
        return [{}]
    keys = list(grid)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def hparams_for(cfg: Config, setting: dict[str, float]) -> HyperParams:
    """The HyperParams of one setting (validated through Config.replace)."""
    return HyperParams.from_config(cfg.replace(**setting))


@dataclass
class SweepResult:
    config: Config
    settings: list[dict[str, float]]
    seeds: list[int]
    metrics: dict[str, np.ndarray]  # (S, num_seeds, num_updates)
    final_params: object  # params pytree with leading (S, num_seeds) axes (host numpy)
    final_obs_norm: object = None  # RunningStats with leading (S, num_seeds) axes


def run_sweep(cfg: Config, settings: list[dict[str, float]], num_seeds: int = 1, tracks=None,
              progress: bool = True) -> SweepResult:
    """Train len(settings) x num_seeds runs as one vmapped program, in chunks of updates."""
    from jaxrace.train.ppo import PPO

    if cfg.num_devices != 1:
        raise ConfigError("sweeps vmap runs on one device: set num_devices=1")
    if num_seeds < 1:
        raise ConfigError(f"num_seeds must be >= 1, got {num_seeds}")
    ppo = PPO(cfg, tracks)
    s_n = len(settings)
    seeds = [cfg.seed + i for i in range(num_seeds)]
    hps = [hparams_for(cfg, st) for st in settings]
    hp = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), num_seeds, axis=0), *hps)
    keys = jnp.tile(jnp.stack([jax.random.PRNGKey(s) for s in seeds]), (s_n, 1))
    state = jax.jit(jax.vmap(ppo.init))(keys, hp)
    chunks: dict[int, object] = {}
    out: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.num_updates, unit="upd", desc=f"sweep {s_n}x{num_seeds}")
    done = 0
    while done < cfg.num_updates:
        k = min(cfg.chunk_updates, cfg.num_updates - done)
        if k not in chunks:
            chunks[k] = jax.jit(jax.vmap(lambda s, k=k: ppo.train_chunk(s, k)))
        state, m = chunks[k](state)
        out.append(jax.device_get(m))
        done += k
        if bar is not None:
            r = out[-1]["return"]
            bar.update(k)
            bar.set_postfix(ret=f"{np.nanmean(r) if np.isfinite(r).any() else float('nan'):.1f}")
    if bar is not None:
        bar.close()
    metrics = {key: np.concatenate([o[key] for o in out], axis=1) for key in out[0]}
    metrics = {key: v.reshape((s_n, num_seeds) + v.shape[1:]) for key, v in metrics.items()}
    split = lambda t: jax.tree.map(
        lambda x: x.reshape((s_n, num_seeds) + x.shape[1:]), jax.device_get(t))
    return SweepResult(cfg, settings, seeds, metrics, split(state.params), split(state.obs_norm))


def _tail_mean(x: np.ndarray) -> float:
    """Mean of the finite values in the last 10% of updates (nan if none)."""
    x = x[..., -max(1, x.shape[-1] // 10):]
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def summarize(res: SweepResult, keys=("return", "ahead", "collisions", "laps", "reward")):
    """(one row per setting with seed mean / std of the final metrics, one row per run)."""
    rows, runs = [], []
    for i, st in enumerate(res.settings):
        row = {"setting": i, **st}
        for key in keys:
            if key not in res.metrics:
                continue
            per_seed = [_tail_mean(res.metrics[key][i, j]) for j in range(len(res.seeds))]
            row[f"final_{key}_mean"] = float(np.nanmean(per_seed)) if np.isfinite(
                per_seed).any() else math.nan
            row[f"final_{key}_std"] = float(np.nanstd(per_seed)) if np.isfinite(
                per_seed).any() else math.nan
            for j, v in enumerate(per_seed):
                if key == "return":
                    runs.append({"setting": i, **st, "seed": res.seeds[j],
                                 "final_return": v})
        rows.append(row)
    return rows, runs


def _name(st: dict) -> str:
    return "_".join(f"{k}={v:g}" for k, v in st.items()) or "base"


def write_results(out_dir, res: SweepResult, plot: bool = True) -> dict:
    """results.csv (per setting), results.json (settings, per-run finals, curves), PNGs."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, runs = summarize(res)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    per_update = res.config.agent_steps_per_update
    curves = {key: np.where(np.isfinite(v), v, None).tolist()
              for key, v in res.metrics.items() if key in ("return", "reward", "ahead")}
    doc = {"config": res.config.to_dict(), "seeds": res.seeds, "settings": res.settings,
           "agent_steps_per_update": per_update, "results": rows, "runs": runs,
           "curves": curves}
    (out / "results.json").write_text(json.dumps(doc, default=float))
    pngs = []
    if plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        x = np.arange(1, res.config.num_updates + 1) * per_update
        for i, st in enumerate(res.settings):
            fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
            for ax, key in zip(axes, ("return", "reward")):
                y = res.metrics[key][i]  # (seeds, updates)
                for j in range(y.shape[0]):
                    ok = np.isfinite(y[j])
                    ax.plot(x[ok], y[j][ok], lw=0.7, alpha=0.4)
                with np.errstate(all="ignore"):
                    mu = np.nanmean(np.where(np.isfinite(y), y, np.nan), axis=0)
                ok = np.isfinite(mu)
                ax.plot(x[ok], mu[ok], "k", lw=1.5, label="seed mean")
                ax.set_title(f"{key} ({_name(st)})", fontsize=9)
                ax.set_xlabel("agent steps")
                ax.legend(fontsize=7)
            fig.tight_layout()
            p = out / f"curve_{i:02d}_{_name(st)}.png"
            fig.savefig(p, dpi=80)
            plt.close(fig)
            pngs.append(str(p))
    return {"csv": str(out / "results.csv"), "json": str(out / "results.json"), "png": pngs}
