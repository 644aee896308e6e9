"""A normal (non-editable) install works anywhere: the wheel carries the tracks and the entry
points, and a tiny training and an evaluation run from an empty folder outside the repo."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    root = tmp_path_factory.mktemp("wheel")
    dist = root / "dist"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist),
                        str(REPO)], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"building the wheel failed:\n{r.stdout}\n{r.stderr}")
    (whl,) = dist.glob("jaxrace-*.whl")
    env_dir = root / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # the dependencies come from this interpreter's site-packages (a plain path entry: the
    # editable jaxrace there is not activated), jaxrace itself only from the wheel
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(whl)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"installing the wheel failed:\n{r.stdout}\n{r.stderr}")
    return env_dir, whl


def test_wheel_ships_the_tracks_and_license(wheel_venv):
    import zipfile

    _, whl = wheel_venv
    names = zipfile.ZipFile(whl).namelist()
    for t in ("default", "narrow", "lab_loop", "varying"):
        assert f"jaxrace/tracks/data/{t}/{t}_map.yaml" in names
        assert f"jaxrace/tracks/data/{t}/{t}_raceline.csv" in names
    assert any(n.endswith("licenses/LICENSE") or n.endswith("/LICENSE") for n in names)


def test_train_and_evaluate_from_an_empty_folder(wheel_venv, tmp_path):
    env_dir, _ = wheel_venv
    bin_ = env_dir / "bin"
    work = tmp_path / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["PATH"] = f"{bin_}{os.pathsep}{env.get('PATH', '')}"
    where = subprocess.run([str(bin_ / "python"), "-c", "import jaxrace; print(jaxrace.__file__)"],
                           capture_output=True, text=True, cwd=work, env=env, check=True)
    assert str(env_dir) in where.stdout, where.stdout  # the wheel, not the repo
    for cmd in ("jaxrace-train", "jaxrace-evaluate", "jaxrace-sweep", "jaxrace-export",
                "jaxrace-raceline", "jaxrace-track", "jaxrace-pose"):
        h = subprocess.run([str(bin_ / cmd), "--help"], capture_output=True, text=True, env=env,
                           cwd=work, timeout=300)
        assert h.returncode == 0 and "usage" in h.stdout.lower(), (cmd, h.stderr[-2000:])
    t = subprocess.run([str(bin_ / "jaxrace-train"), "--preset", "test", "--set", "num_updates=4",
                        "--out", "run"], capture_output=True, text=True, cwd=work, env=env,
                       timeout=900)
    assert t.returncode == 0, t.stderr[-3000:]
    e = subprocess.run([str(bin_ / "jaxrace-evaluate"), "run", "--episodes", "4", "--max-time", "3",
                        "--no-pictures", "--out", "ev"], capture_output=True, text=True, cwd=work,
                       env=env, timeout=900)
    assert e.returncode == 0, e.stderr[-3000:]
    assert '"overtake_success"' in e.stdout.strip().splitlines()[-1]
