"""TrackSet's packed distance fields: layout, and every consumer reading a track in a packed stack
of differently sized maps exactly as it reads that track alone (scans on both backends,
distance_at, wall collisions)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.sim import lidar
from jaxrace.sim.collision import footprint_points, wall_collision
from jaxrace.tracks import registry
from jaxrace.tracks.maps import MapError, OccupancyMap, distance_field
from jaxrace.tracks.registry import TrackData, cell_index, distance_at, stack_tracks

# (rows, cols, resolution m, origin [x, y, yaw]): three sizes, two resolutions, a rotated map
MAPS = [(60, 90, 0.05, (-1.0, -0.5, 0.0)), (130, 40, 0.1, (2.0, -3.0, 0.3)),
        (25, 25, 0.05, (0.0, 0.0, -1.2))]


def _track(i, rows, cols, res, origin):
    rng = np.random.default_rng(i)
    free = np.ones((rows, cols), bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    for _ in range(4):  # a few posts so rays end at different depths
        r, c = rng.integers(3, rows - 5), rng.integers(3, cols - 5)
        free[r : r + 3, c : c + 2] = False
    m = OccupancyMap(free, res, origin)
    line = np.zeros((8, 7))
    return TrackData(f"t{i}", m, distance_field(m), line, 1.0, np.zeros((4, 4)), line)


@pytest.fixture(scope="module")
def tracks():
    return [_track(i, *spec) for i, spec in enumerate(MAPS)]


def _poses(td, n, seed):
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(td.sdf > 2 * td.map.resolution)
    pick = rng.integers(0, len(rows), n)
    xy = td.map.cell_to_world(np.stack([cols[pick] + 0.5, rows[pick] + 0.5], 1))
    return np.concatenate([xy, rng.uniform(-np.pi, np.pi, (n, 1))], 1).astype(np.float32)


def _points(td, n, seed):
    """World points over the map and well beyond it on every side."""
    rng = np.random.default_rng(seed)
    h, w = td.sdf.shape
    colrow = rng.uniform([-20.0, -20.0], [w + 20.0, h + 20.0], (n, 2))
    return td.map.cell_to_world(colrow).astype(np.float32)


def test_packed_layout(tracks):
    ts = stack_tracks(tracks)
    shapes = [(r + 2, c + 2) for r, c, _, _ in MAPS]
    sizes = [h * w for h, w in shapes]
    assert ts.sdf.shape == (sum(sizes),) and ts.sdf.dtype == jnp.float32
    assert ts.sdf_shape.tolist() == [list(s) for s in shapes]
    assert ts.sdf_offset.tolist() == [0, sizes[0], sizes[0] + sizes[1]]
    assert ts.sdf_offset.dtype == jnp.int32 and ts.sdf_shape.dtype == jnp.int32
    assert ts.num_tracks == 3
    for k, td in enumerate(tracks):
        grid = ts.sdf_grid(k)
        assert np.array_equal(grid[1:-1, 1:-1], td.sdf.astype(np.float32))
        assert not grid[0].any() and not grid[-1].any() and not grid[:, 0].any() and not grid[:, -1].any()


def test_too_many_cells_is_a_clear_error(tracks, monkeypatch):
    monkeypatch.setattr(registry, "MAX_PACKED_CELLS", 1000)
    with pytest.raises(MapError, match="int32"):
        stack_tracks(tracks)


def test_distance_and_collisions_alone_equal_packed(tracks):
    ts = stack_tracks(tracks)
    pts_car = jnp.asarray(footprint_points(0.58, 0.31, 0.05))
    dist = jax.jit(distance_at)
    hit = jax.jit(lambda t, i, poses: jax.vmap(lambda p: wall_collision(t, i, p, pts_car))(poses))
    for k, td in enumerate(tracks):
        alone = stack_tracks([td])
        xy = jnp.asarray(_points(td, 3000, k))
        d_alone = np.asarray(dist(alone, jnp.int32(0), xy))
        d_packed = np.asarray(dist(ts, jnp.int32(k), xy))
        assert np.array_equal(d_alone, d_packed)
        # the definition: the map's own field inside, 0 (obstacle) outside
        cr = np.floor(td.map.world_to_cell(np.asarray(xy, np.float64)) + 1e-6).astype(int)
        h, w = td.sdf.shape
        inside = (cr[:, 0] >= 0) & (cr[:, 0] < w) & (cr[:, 1] >= 0) & (cr[:, 1] < h)
        far = ~inside & ((cr[:, 0] < -1) | (cr[:, 0] > w) | (cr[:, 1] < -1) | (cr[:, 1] > h))
        assert far.sum() > 100 and not d_packed[far].any()
        core = inside & (cr[:, 0] > 0) & (cr[:, 0] < w - 1) & (cr[:, 1] > 0) & (cr[:, 1] < h - 1)
        assert np.allclose(d_packed[core], td.sdf[cr[core, 1], cr[core, 0]], atol=1e-6)
        # cell indices stay inside the track's own grid
        idx = np.asarray(cell_index(ts, jnp.int32(k), xy))
        off, size = int(ts.sdf_offset[k]), int(np.prod(ts.sdf_shape[k]))
        assert idx.min() >= off and idx.max() < off + size
        rng = np.random.default_rng(10 + k)
        poses = jnp.asarray(np.concatenate([np.asarray(xy[:400]),
                                            rng.uniform(-np.pi, np.pi, (400, 1))], 1), jnp.float32)
        c_alone = np.asarray(hit(alone, jnp.int32(0), poses))
        c_packed = np.asarray(hit(ts, jnp.int32(k), poses))
        assert np.array_equal(c_alone, c_packed) and 0 < c_packed.sum() < len(c_packed)


def _native_or_skip(backend):
    if backend == "native":
        from jaxrace.sim import native

        if not native.available():
            pytest.skip(f"native LiDAR kernel unavailable: {native.reason()}")


@pytest.mark.parametrize("backend, angle_table", [("jax", 0), ("native", 0), ("native", 2000)])
def test_scans_alone_equal_packed(tracks, backend, angle_table):
    _native_or_skip(backend)
    ts = stack_tracks(tracks)
    spec = lidar.LidarSpec(num_beams=181, fov=4.7, max_range=12.0, angle_table=angle_table,
                           backend=backend)

    @jax.jit
    def scans(t, tid, poses):
        return jax.vmap(lambda i, p: lidar.scan(t, i, p, spec))(tid, poses)

    poses = [_poses(td, 12, k) for k, td in enumerate(tracks)]
    alone = [np.asarray(scans(stack_tracks([td]), jnp.zeros(12, jnp.int32), jnp.asarray(p)))
             for td, p in zip(tracks, poses)]
    # one batch mixing the three tracks of the packed stack reads each track's own field
    tid = jnp.asarray(np.repeat(np.arange(3), 12), jnp.int32)
    packed = np.asarray(scans(ts, tid, jnp.asarray(np.concatenate(poses))))
    assert np.array_equal(packed, np.concatenate(alone))
    assert np.all(packed > 0) and np.any(packed < spec.max_range)


def test_native_rejects_an_inconsistent_trackset(tracks):
    _native_or_skip("native")
    ts = stack_tracks(tracks)
    bad = ts.replace(sdf_offset=ts.sdf_offset.at[2].set(ts.sdf.shape[0]))
    spec = lidar.LidarSpec(num_beams=8, backend="native")
    with pytest.raises(Exception, match="outside the sdf"):
        np.asarray(lidar.scan(bad, jnp.int32(0), jnp.asarray(_poses(tracks[0], 1, 0)[0]), spec))
