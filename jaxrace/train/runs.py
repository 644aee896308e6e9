"""Run folders: refuse to clobber, one writer at a time, metrics appended, process 0 writes.

A run folder (what `jaxrace-train --out DIR` and each run of a sweep write) holds:

- ``config.json``: the resolved Config (Config.to_dict), written once the run has started;
- ``checkpoint/``: the latest TrainState (jaxrace.train.checkpoint), plus optional
  ``checkpoints/update_XXXXXXX`` (keep-last-N) and ``checkpoints/best`` (keep-best);
- ``metrics.csv``: one row per update, appended chunk by chunk;
- ``curves.png``, ``tb/`` (TensorBoard events), ``wandb/`` (Weights & Biases files);
- ``.lock`` while a process writes into it (pid and host, see `RunLock`).

The order a command follows: check everything (config, tracks, checkpoint) first, then
`claim` the folder (refuses an existing run unless resuming or overwriting, takes the lock) and
only then write. On several hosts only process 0 (`is_writer`) claims and writes.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import shutil
import socket
import time
from pathlib import Path

__all__ = [
    "LOCK_FILE",
    "RUN_FILES",
    "RunError",
    "RunLock",
    "append_rows",
    "barrier",
    "budget_stop",
    "claim",
    "has_run",
    "is_writer",
    "read_rows",
    "truncate_rows",
    "write_config",
]

LOCK_FILE = ".lock"
# What a run writes (removed by --overwrite; nothing else in the folder is touched).
RUN_FILES = ("config.json", "checkpoint", "checkpoints", "metrics.csv", "eval.csv", "curves.png",
             "tb", "wandb", "wandb_id", "result.json")


class RunError(RuntimeError):
    """A run folder that may not be written: an existing run, or another writer holds it."""


def is_writer() -> bool:
    """True in the process that writes logs and checkpoints (process 0 of a multi-host job)."""
    import jax

    return jax.process_index() == 0


_BARRIERS = [0]


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Wait until every process of a multi-process job reaches this point (no-op alone).

    Uses the coordination service of jax.distributed (no device collective), so processes
    whose compiles finish at different times meet before the first collective, whose own
    rendezvous (the CPU collectives' context) waits only ~30 s.
    """
    import jax

    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the client has no public handle

    _BARRIERS[0] += 1
    distributed.global_state.client.wait_at_barrier(f"jaxrace-{name}-{_BARRIERS[0]}",
                                                    int(timeout_s * 1000))


def has_run(folder) -> bool:
    """Whether `folder` already holds a run (a config, checkpoint or metrics)."""
    f = Path(folder)
    return any((f / n).exists() for n in ("config.json", "checkpoint", "metrics.csv"))


class RunLock:
    """An exclusive lock file (O_CREAT | O_EXCL) holding ``pid host time``.

    A lock left by a process that no longer exists on this host is stale and taken over; a
    lock of a live process (or of another host) raises RunError naming the holder.
    """

    def __init__(self, folder):
        self.path = Path(folder) / LOCK_FILE
        self.held = False

    def _holder(self) -> tuple[int | None, str]:
        try:
            parts = self.path.read_text().split()
            return int(parts[0]), parts[1] if len(parts) > 1 else ""
        except (OSError, ValueError, IndexError):
            return None, ""

    def _stale(self) -> bool:
        pid, host = self._holder()
        if pid is None:  # unreadable: a writer that died between create and write, or garbage
            try:
                return time.time() - self.path.stat().st_mtime > 10.0
            except FileNotFoundError:
                return True
        if host and host != socket.gethostname():
            return False  # cannot tell from here
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False

    def _busy(self) -> RunError:
        pid, host = self._holder()
        return RunError(f"run folder {self.path.parent} is in use by another process (pid {pid} "
                        f"on {host or 'unknown host'}; lock file {self.path}); wait for it to "
                        f"finish or choose another --out")

    def check(self) -> None:
        """Raise RunError now if a live process holds the lock (a cheap early check)."""
        if self.path.exists() and not self._stale():
            raise self._busy()

    def acquire(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if self._stale():
                    try:
                        self.path.unlink()
                    except FileNotFoundError:
                        pass
                    continue
                raise self._busy() from None
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()} {socket.gethostname()} {time.time():.0f}\n")
            self.held = True
            return self
        raise RunError(f"could not take the lock {self.path}")

    def release(self) -> None:
        if self.held:
            pid, _ = self._holder()
            if pid == os.getpid():
                try:
                    self.path.unlink()
                except FileNotFoundError:
                    pass
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def claim(folder, resume: bool = False, overwrite: bool = False) -> RunLock:
    """Lock `folder` for this run, refusing to clobber an existing one.

    An existing run is an error unless `resume` (continue it) or `overwrite` (its run files,
    RUN_FILES, are removed once the lock is held). Returns the held RunLock.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise RunError(f"--out {folder} exists and is not a folder")
    if has_run(folder) and not (resume or overwrite):
        raise RunError(f"{folder} already holds a run (config.json / checkpoint / metrics.csv); "
                       f"use --resume {folder} to continue it, --overwrite to replace it, or "
                       f"another --out")
    lock = RunLock(folder).acquire()
    if overwrite and not resume:
        for name in RUN_FILES:
            p = folder / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    return lock


def write_config(folder, config) -> Path:
    """config.json (atomically) of a Config."""
    p = Path(folder) / "config.json"
    tmp = p.with_name(f".config.json.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(config.to_dict(), indent=1))
    os.replace(tmp, p)
    return p


# ------------------------------------------------------------------------------ metrics CSV


def read_rows(path) -> list[dict]:
    p = Path(path)
    if not p.is_file() or not p.stat().st_size:
        return []
    with p.open(newline="") as f:
        return list(csv.DictReader(f))


def _header(path: Path) -> list[str] | None:
    if not path.is_file() or not path.stat().st_size:
        return None
    with path.open(newline="") as f:
        return next(csv.reader(f), None)


def _rewrite(path: Path, cols: list[str], rows: list[dict]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def append_rows(path, rows: list[dict]) -> None:
    """Append rows to a CSV (header written when the file is new; flushed and fsynced).

    Rows keep the file's columns; a row with a column the file lacks rewrites it once with the
    union of columns (old rows get empty cells).
    """
    path = Path(path)
    if not rows:
        return
    cols = _header(path)
    new_cols = list(dict.fromkeys(k for r in rows for k in r))
    if cols is not None and any(k not in cols for k in new_cols):
        cols = list(dict.fromkeys(cols + new_cols))
        _rewrite(path, cols, read_rows(path))
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols or new_cols, extrasaction="ignore")
        if cols is None:
            w.writeheader()
        w.writerows(rows)
        f.flush()
        try:
            os.fsync(f.fileno())
        except OSError as e:  # e.g. a pipe or a filesystem without fsync
            if e.errno not in (errno.EINVAL, errno.ENOTSUP):
                raise


def truncate_rows(path, keep_until: int) -> int:
    """Drop rows whose `update` exceeds keep_until (a resume from an earlier checkpoint).

    Rewrites the file only when there is something to drop; returns the rows kept.
    """
    path = Path(path)
    rows = read_rows(path)
    keep = [r for r in rows if int(float(r["update"])) <= keep_until]
    if len(keep) != len(rows):
        _rewrite(path, _header(path) or list(rows[0]), keep)
    return len(keep)


# ------------------------------------------------------------------------------ time budget


# chunks after which a budgeted run (re)fits its end from the mean speed so far: the first
# chunks can run at half the later speed (early crashes), so a fit on chunk 1 alone can end a
# 19-minute budget after 11 minutes (docs/decisions.md)
BUDGET_REFITS = frozenset({1, 3, 10, 30, 100})


def budget_stop(budget_s: float, elapsed_s: float, per_update_s: float, done: int,
                stop_at: int, reserve_s: float) -> int:
    """The update count that fits a wall-clock budget: `done` plus whole updates of
    per_update_s in what is left after elapsed_s and a reserve (s) for the end of the run,
    never past stop_at and never before done."""
    left = budget_s - elapsed_s - reserve_s
    fit = done + max(int(left / per_update_s), 0) if per_update_s > 0 else stop_at
    return max(done, min(stop_at, fit))
