"""Sweeps: a grid of 2 settings x 2 seeds is one vmapped program giving 4 distinct runs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxrace.train.config import Config, ConfigError, enable_compilation_cache
from jaxrace.train.sweep import grid_settings, parse_grid, run_sweep, write_results

REPO = Path(__file__).resolve().parents[1]
GRID = ["lr=1e-4,2e-3"]
OVER = {"num_updates": 6, "chunk_updates": 3}


def test_parse_grid():
    g = parse_grid(["lr=1e-4,3e-4", "ent=0,0.01", "rew.collision=-5,-10"])
    assert g == {"lr": [1e-4, 3e-4], "ent_coef": [0.0, 0.01], "rew_collision": [-5.0, -10.0]}
    assert len(grid_settings(g)) == 8
    assert grid_settings({}) == [{}]
    with pytest.raises(ConfigError, match="cannot sweep 'num_envs'"):
        parse_grid(["num_envs=8,16"])
    with pytest.raises(ConfigError, match="must be numbers"):
        parse_grid(["lr=fast"])
    with pytest.raises(ConfigError, match="given twice"):
        parse_grid(["ent=0", "ent_coef=0.1"])


def test_sweep_two_settings_two_seeds(tmp_path):
    enable_compilation_cache()
    cfg = Config.preset("test", **OVER)
    res = run_sweep(cfg, grid_settings(parse_grid(GRID)), num_seeds=2, progress=False)
    assert res.metrics["loss"].shape == (2, 2, cfg.num_updates)
    assert np.isfinite(res.metrics["loss"]).all()
    k = res.final_params["params"]["actor_0"]["kernel"]  # (settings, seeds, in, out)
    flat = np.asarray(k).reshape(4, -1)
    assert len({flat[i].tobytes() for i in range(4)}) == 4  # 4 distinct runs
    # same seed, different lr: the traced lr took effect; same lr, different seed: the envs differ
    r = res.metrics["reward"]
    assert not np.allclose(r[0, 0], r[0, 1]) and not np.allclose(flat[0], flat[2])
    # the vmapped lr really is per run: the Adam step size scales with it
    assert np.allclose(res.metrics["lr"][0], 1e-4) and np.allclose(res.metrics["lr"][1], 2e-3)
    paths = write_results(tmp_path, res)
    with open(paths["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [float(r["lr"]) for r in rows] == [1e-4, 2e-3]
    doc = json.loads(Path(paths["json"]).read_text())
    assert len(doc["runs"]) == 4 and len(paths["png"]) == 2


def test_sweep_script(tmp_path):
    """The CLI (same programs as above, so the persistent cache makes it cheap)."""
    out = tmp_path / "sw"
    cmd = [sys.executable, str(REPO / "scripts" / "sweep.py"), "--config", "test", "--grid",
           *GRID, "--seeds", "2", "--out", str(out), "--no-progress", "--set",
           *(f"{k}={v}" for k, v in OVER.items())]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["runs"] == 4 and Path(r["csv"]).is_file() and Path(r["json"]).is_file()
    assert all(Path(x).is_file() for x in r["png"])
    bad = subprocess.run([sys.executable, str(REPO / "scripts" / "sweep.py"), "--config", "test",
                          "--grid", "hidden=8,16", "--out", str(out)], capture_output=True,
                         text=True, cwd=REPO, timeout=300, check=False)
    assert bad.returncode == 2 and "cannot sweep 'hidden'" in bad.stderr

