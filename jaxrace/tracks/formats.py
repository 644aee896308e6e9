"""Centerline and raceline CSV files in the f1tenth_racetracks formats (host side).

- Centerline: `# x_m, y_m, w_tr_right_m, w_tr_left_m`, comma separated, an open loop (the first
  row is not repeated). Widths are the distances (m) from the point to the right / left wall, as
  seen in the driving direction.
- Raceline: TUM export, `# s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2`, `;` separated,
  a closed loop (the last row repeats the first with s = lap length). psi is the heading with 0
  along +x, wrapped to [0, 2pi) as f1tenth_racetracks writes it; kappa > 0 turns left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "RACELINE_COLUMNS",
    "CsvError",
    "read_centerline_csv",
    "read_raceline_csv",
    "write_centerline_csv",
    "write_raceline_csv",
]

RACELINE_COLUMNS = ("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2")


class CsvError(ValueError):
    """A centerline or raceline CSV is missing or malformed."""


def _load(path: Path, delimiter: str, ncols: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise CsvError(f"{what} CSV not found: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(delimiter)]
        if len(parts) == 1 and delimiter == ";" and "," in line:
            raise CsvError(f"{what} CSV {path} line {lineno}: expected ';' separators")
        if len(parts) < ncols:
            raise CsvError(
                f"{what} CSV {path} line {lineno}: expected {ncols} columns, got {len(parts)}"
            )
        try:
            rows.append([float(p) for p in parts[:ncols]])
        except ValueError as e:
            raise CsvError(f"{what} CSV {path} line {lineno}: not a number ({e})") from e
    if len(rows) < 4:
        raise CsvError(f"{what} CSV {path} has {len(rows)} data rows; a loop needs at least 4")
    arr = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise CsvError(f"{what} CSV {path} contains non-finite values")
    return arr


def read_centerline_csv(path: str | Path) -> np.ndarray:
    """(N, 4) [x, y, w_right, w_left] in metres, open loop (a repeated last row is dropped)."""
    path = Path(path)
    arr = _load(path, ",", 4, "centerline")
    if np.allclose(arr[0, :2], arr[-1, :2]):
        arr = arr[:-1]
    if np.any(arr[:, 2:] <= 0):
        raise CsvError(f"centerline CSV {path}: track widths must be positive")
    return arr


def write_centerline_csv(path: str | Path, centerline: np.ndarray) -> None:
    """Write (N, 4) [x, y, w_right, w_left] as an open loop."""
    c = np.asarray(centerline, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 4:
        raise ValueError(f"centerline must be (N, 4), got {c.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, c, delimiter=", ", fmt="%.7f", header="x_m, y_m, w_tr_right_m, w_tr_left_m")


def read_raceline_csv(path: str | Path) -> np.ndarray:
    """(M, 7) [s, x, y, psi, kappa, vx, ax] as an open loop: the closing row is dropped.

    The lap length is `s[-1] + |p[0] - p[-1]|` of the open loop.
    """
    path = Path(path)
    arr = _load(path, ";", 7, "raceline")
    if np.any(np.diff(arr[:, 0]) <= 0):
        raise CsvError(f"raceline CSV {path}: arc length s must increase strictly")
    if np.allclose(arr[0, 1:3], arr[-1, 1:3], atol=1e-6):
        arr = arr[:-1]
    return arr


def write_raceline_csv(path: str | Path, raceline: np.ndarray, header_lines=()) -> None:
    """Write (M, 7) open-loop [s, x, y, psi, kappa, vx, ax], closing it (last row = first, s = L).

    psi is written wrapped to [0, 2pi) as f1tenth_racetracks does.
    """
    r = np.asarray(raceline, dtype=np.float64).copy()
    if r.ndim != 2 or r.shape[1] != 7:
        raise ValueError(f"raceline must be (M, 7), got {r.shape}")
    lap = r[-1, 0] + float(np.hypot(*(r[0, 1:3] - r[-1, 1:3])))
    closing = r[:1].copy()
    closing[0, 0] = lap
    r = np.concatenate([r, closing])
    r[:, 3] = np.mod(r[:, 3], 2 * np.pi)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    head = "\n".join(list(header_lines) + ["; ".join(RACELINE_COLUMNS)])
    np.savetxt(path, r, delimiter="; ", fmt="%.7f", header=head)
