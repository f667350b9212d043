"""Majorant grids and their 3D-DDA traversal (as pbrt-v4's DDAMajorantIterator).

Null-collision tracking samples tentative collisions with a majorant
mu(x) >= max_channel tau(x). One global majorant wastes work in sparse volumes,
so each medium's bounding box is cut into coarse cells holding the maximum of
tau over every voxel whose trilinear support touches the cell; a ray walks the
cells with a 3D digital differential analyser and samples free flights
piecewise: t with  -ln(1-u) = integral_0^t mu(s) ds.

Cells trade DDA steps against tentative collisions: a cell step costs about what a lookup at a
tentative collision costs, so a grid whose bound is as tight at one cell (a smooth RGB field
whose channels peak in different places) walks 3x faster without cells, and a sparse one wants
32-64. ``walk_cost`` models the work per unit length of a free flight and a shadow ray, and each
medium gets the ``AUTO_CELLS`` resolution where it is least unless the user fixes one
(``benchmarks/majorant_cells.py`` times the walks at every resolution beside the choice).

Where tau's channels differ (RGB extinction), the free flights' spectral tracking weighs channel k
at a null collision by (mu - tau_k)/(mu - tau_q), tau_q the channel weights' mean of tau
(``mc_tracking``): where the weighted channels reach the majorant, that ratio grows without bound
for the others. The flights' majorant is therefore ``CHROMATIC_SLACK`` times the cell's largest
spread between channels, max_k tau_k - min_k tau_k, above max_k tau_k, which bounds those weights
by 1 + 1/CHROMATIC_SLACK; a grey medium's majorant is unchanged, and the shadow rays' residual
rate (``channel_spread``) does not include it.

Homogeneous media get one unbounded cell (no DDA steps) and are flagged, so that
the trackers use closed forms there (exp(-tau·l); free flights sampled exactly).
Tables of every medium of a scene are concatenated so that the traversal is
generic over the per-lane medium index (1-based; 0 is vacuum).
"""
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from .media import optical_properties


def block_ranges(n, cells):
    """Inclusive voxel index ranges [lo, hi] touched by each of ``cells`` blocks over ``n`` voxels.

    Voxel centres sit at (i + 0.5)/n; a lookup at u blends voxels floor(u·n - 0.5)
    and the next, so block j = [j/cells, (j+1)/cells] needs that whole range.
    """
    j = np.arange(cells)
    lo = np.floor(j * n / cells - 0.5).astype(np.int64)
    hi = np.floor((j + 1) * n / cells - 0.5).astype(np.int64) + 1
    return np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1)


def block_max(data, res, reduce=np.max, channels=False):
    """Conservative block maxima (``reduce=np.min``: minima) over every voxel whose
    trilinear support touches a block, of a grid [z, y, x] or [z, y, x, C] -> [rz, ry, rx]
    (``channels``: [z, y, x, C] -> [rz, ry, rx, C], per channel)."""
    a = np.asarray(data, dtype=np.float32)
    if a.ndim == 4 and not channels:
        a = reduce(a, axis=3)
    for axis, cells in zip((2, 1, 0), res):            # res is (rx, ry, rz)
        lo, hi = block_ranges(a.shape[axis], cells)
        a = np.stack([reduce(a[(slice(None),) * axis + (slice(l, h + 1),)], axis=axis)
                      for l, h in zip(lo, hi)], axis=axis)
    return a


def grid_resolution(extent, voxels, cells):
    """Cells per axis (rx, ry, rz): ``cells`` along the longest world axis, near-cubic cells,
    never more than the voxel count (at least 1)."""
    extent = np.maximum(np.asarray(extent, dtype=np.float64), 1e-30)
    r = np.rint(cells * extent / extent.max()).astype(np.int64)
    return tuple(int(v) for v in np.clip(r, 1, np.asarray(voxels)))


def _volume_bbox(medium, hint):
    """World AABB of a Mitsuba grid medium, found by probing ``intersect_aabb``.

    The medium only exposes the slab test, so find a point inside (a lattice
    over ``hint``, the boundary shapes' box) and cast axis-aligned rays through it.
    """
    lo, hi = np.array(hint.min), np.array(hint.max)
    g = (np.arange(9) + 0.5) / 9
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * (hi - lo) + lo
    n = len(pts)
    big = float(np.abs(np.concatenate([lo, hi])).max() + 1) * 4
    o = mi.Point3f(*(np.float32(v) for v in (pts[:, 0] - big, pts[:, 1], pts[:, 2])))
    hit, t0, t1 = medium.intersect_aabb(mi.Ray3f(o, mi.Vector3f(1, 0, 0)))
    x = pts[:, 0] - big
    inside = np.array(hit) & (x + np.array(t0) <= pts[:, 0]) & (pts[:, 0] <= x + np.array(t1))
    if not inside.any():
        return None
    c = pts[np.argmax(inside)]
    box = []
    for axis in range(3):
        o = c.copy()
        o[axis] -= big
        d = [0.0, 0.0, 0.0]
        d[axis] = 1.0
        _, t0, t1 = medium.intersect_aabb(mi.Ray3f(mi.Point3f(*map(float, o)), mi.Vector3f(*d)))
        box.append((o[axis] + float(t0[0]), o[axis] + float(t1[0])))
    return mi.ScalarBoundingBox3f([b[0] for b in box], [b[1] for b in box])


def _verify(medium, bbox, res, grid, low, n=1 << 14, seed=7):
    """True when sampled extinction lies within the cell bounds (a guard on the bbox/transform)."""
    rng = np.random.default_rng(seed)
    u = rng.random((n, 3))
    lo, ext = np.array(bbox.min), np.array(bbox.extents())
    p = u * ext + lo
    with dr.suspend_grad():
        st, _, _ = optical_properties(medium, mi.Point3f(p[:, 0], p[:, 1], p[:, 2]), mi.Bool(True))
        st = np.array(st).reshape(dr.size_v(mi.Spectrum), -1)
    cell = np.minimum((u * np.array(res)).astype(np.int64), np.array(res) - 1)
    idx = cell[:, 2], cell[:, 1], cell[:, 0]
    return bool(np.all(st.max(axis=0) <= grid[idx] * (1 + 1e-5) + 1e-6)
                and np.all(st.T >= low[idx].reshape(n, -1) * (1 - 1e-5) - 1e-6))


def _homogeneous_range(medium):
    with dr.suspend_grad():
        st, _, _ = optical_properties(medium, mi.Point3f(0, 0, 0), mi.Bool(True))
    st = np.array(st)
    return np.full((1, 1, 1), st.max(), np.float32), np.full((1, 1, 1), st.min(), np.float32)


def _volume_range(medium, params, bbox):
    """One cell for a sigma_t that is not a grid: Mitsuba's own majorant (the volume's maximum);
    a constant volume's channels bound it exactly on both sides, other volumes' minorant is 0."""
    with dr.suspend_grad():
        mei = dr.zeros(mi.MediumInteraction3f, 1)
        hi = float(np.max(np.array(medium.get_majorant(mei))))
        grey = np.full((1, 1, 1), hi, np.float32)
        if any(k.endswith("sigma_t.value.value") for k in params.keys()):
            st, _, _ = optical_properties(medium, mi.Point3f(*map(float, bbox.center())), mi.Bool(True))
            st = np.minimum(np.array(st, np.float32).ravel(), hi).reshape(1, 1, 1, -1)
            return grey + CHROMATIC_SLACK * float(st.max() - st.min()), st, st
    return grey, np.zeros((1, 1, 1), np.float32), grey


CHROMATIC_SLACK = 1.0   # the flights' majorant above max_k tau_k, in channel spreads (module docstring):
                        # null weights <= 2. Per-sample variance at 0 / 0.25 / 0.5 / 1 / 2 on
                        # hetero_spectral_sigmat, side by side: 1.99 / 1.78 / 1.71 / 1.66 / 1.60e-2
                        # for 1-5% more time; at 0 / 1 on three RGB test grids: 3.06 / 2.67e-2,
                        # 1.77 / 1.53e-1, 1.59 / 1.17e-1 (equal-time ratio to volpathmis 2-10% lower)
AUTO_CELLS = (1, 2, 4, 8, 16, 32, 64)   # the resolutions an automatic majorant grid chooses from
LOOKUP_COST = 1.5   # a tentative collision (a medium lookup) in DDA cell steps: fits of walk times
                    # at 1-64 cells gave 1.0-1.4; at 1.5 the chosen walks take 1.00-1.19x the fastest
                    # resolution's on five scenes (benchmarks/majorant_cells.py)


def medium_grid(scene, medium, cells, boundary_bbox, residual, memo=None):
    """(bbox or None for unbounded, res (rx, ry, rz), majorant, minorant, channel majorant) of one
    medium: numpy [rz, ry, rx] bounds of the max- and min-channel extinction, the minorant and
    the channel majorant per channel ([rz, ry, rx, C]) where the volume gives them (grid and
    constant volumes; else the grey bounds). A grid medium gets ``cells`` cells along its longest
    axis, or with ``cells`` None the ``AUTO_CELLS`` resolution of least ``walk_cost`` (``residual``:
    the shadow rays' collision rate in units of the cell's ``spread``); ``memo`` (a dict, voxel
    counts -> resolution) keeps that choice for the next build of the same medium."""
    if medium.is_homogeneous():
        grid, low = _homogeneous_range(medium)
        return None, (1, 1, 1), grid, low, grid
    if hasattr(medium, "majorant_grid"):
        bbox = mi.ScalarBoundingBox3f(medium.bbox())

        def bounds(res):
            grid = np.asarray(medium.majorant_grid(res), np.float32)
            low = (np.asarray(medium.minorant_grid(res), np.float32) if hasattr(medium, "minorant_grid")
                   else np.zeros_like(grid))
            spread = np.asarray(medium.channel_range_grid(res), np.float32)
            return grid + CHROMATIC_SLACK * spread, low, grid
        return (bbox,) + _cheapest(bbox, medium.resolution(), cells, bounds, residual, memo)
    params = mi.traverse(medium)
    key = next((k for k in params.keys() if k.endswith("sigma_t.data")), None)
    bbox = _volume_bbox(medium, boundary_bbox)
    if bbox is None:
        zero = np.zeros((1, 1, 1), np.float32)
        return boundary_bbox, (1, 1, 1), zero, zero, zero
    if key is None:
        return (bbox, (1, 1, 1)) + _volume_range(medium, params, bbox)
    data = np.array(params[key]) * float(params["scale"]) if "scale" in params else np.array(params[key])

    spread = data.max(axis=3) - data.min(axis=3) if data.ndim == 4 else np.zeros(data.shape[:3], np.float32)

    def bounds(res):
        return (block_max(data, res) + CHROMATIC_SLACK * block_max(spread, res),
                block_max(data, res, np.min, channels=True), block_max(data, res, channels=True))
    res, grid, low, high = _cheapest(bbox, data.shape[2::-1], cells, bounds, residual, memo)
    if not _verify(medium, bbox, res, grid, low):
        warnings.warn("dvr_multiple_mc: medium %r: sampled extinction exceeds the block bounds "
                      "(rotated volume?); using one global majorant" % medium.id())
        res = (1, 1, 1)
        high = np.full((1, 1, 1), float(data.max()) * 1.01, np.float32)
        grid, low = high + CHROMATIC_SLACK * float(spread.max()), np.zeros((1, 1, 1), np.float32)
    return bbox, res, grid, low, high


def _cheapest(bbox, voxels, cells, bounds, residual, memo):
    """(res, majorant, minorant, channel majorant) at ``cells`` cells along the longest axis, else at
    the ``AUTO_CELLS`` resolution of least ``walk_cost``, or the one ``memo`` holds for these
    ``voxels`` (``bounds(res)``: the three bounds at a resolution)."""
    key = tuple(int(v) for v in voxels)
    if not cells and memo is not None and key in memo:
        return (memo[key],) + tuple(bounds(memo[key]))
    best, seen = None, set()
    for c in (cells,) if cells else AUTO_CELLS:
        res = grid_resolution(bbox.extents(), voxels, c)
        if res in seen:
            continue
        seen.add(res)
        b = bounds(res)
        cost = walk_cost(bbox.extents(), res, *b, residual)
        if best is None or cost < best[0]:
            best = (cost, res) + tuple(b)
    if not cells and memo is not None:
        memo[key] = best[1]
    return best[1:]


def walk_cost(extent, res, grid, low, high, residual):
    """Expected work per unit length of a free flight plus a shadow ray of random direction and
    position in the box: each walks sum_i |d_i|·res_i/extent_i cell steps (1/2 per axis on average
    over directions) and meets tentative collisions at the majorant (the free flight) and at
    ``residual``·spread (the shadow ray), their volume means; a collision costs ``LOOKUP_COST``
    steps."""
    steps = 0.5 * float(np.sum(np.asarray(res, np.float64) / np.maximum(np.asarray(extent, np.float64), 1e-30)))
    collisions = float(np.mean(grid)) + residual * float(np.mean(channel_spread(grid, low, high)[1]))
    return 2 * steps + LOOKUP_COST * collisions


def channel_spread(grid, low, high):
    """(minorant per channel, spread) of cell bounds: the minorant ``low`` and channel majorant
    ``high`` (grey or per channel) clamped to the majorant ``grid``, and per cell the largest
    channel range max_k (mu_k - c_k)."""
    nc = dr.size_v(mi.Spectrum)
    g = np.asarray(grid, np.float32)
    lo = np.minimum(np.broadcast_to(np.asarray(low, np.float32).reshape(g.shape + (-1,)), g.shape + (nc,)), g[..., None])
    hi = np.minimum(np.broadcast_to(np.asarray(high, np.float32).reshape(g.shape + (-1,)), g.shape + (nc,)), g[..., None])
    return lo, (hi - lo).max(-1)


class MajorantTables:
    """Per-medium grid parameters gathered by medium index inside the kernel; ``homogeneous``
    flags the closed-form media; ``tracked`` / ``closed_form``: some medium is not / is homogeneous;
    ``chromatic``: some homogeneous medium's channels differ. The minorant ``low`` holds one value
    per channel and cell (a grey bound repeated), ``spread`` per cell the largest channel range
    max_k (mu_k - c_k) of the channel majorants mu_k over it (the shadow rays' residual rate)."""

    def __init__(self, entries):
        nc = dr.size_v(mi.Spectrum)
        bmin, bext, res, off, unb, data = [[0.0] * 3], [[1.0] * 3], [[1] * 3], [0], [True], [0.0]
        low, spread = [0.0] * nc, [0.0]
        homogeneous, chromatic = [False], False
        for bbox, r, grid, lgrid, hgrid, hom, chrom in entries:
            chromatic |= chrom
            homogeneous.append(hom)
            unbounded = bbox is None
            bmin.append([0.0] * 3 if unbounded else list(bbox.min))
            bext.append([1.0] * 3 if unbounded else [max(e, 1e-30) for e in bbox.extents()])
            res.append(list(r))
            off.append(len(data))
            unb.append(unbounded)
            data += list(np.asarray(grid, np.float32).ravel())
            lo, sp = channel_spread(grid, lgrid, hgrid)
            low += list(lo.ravel())
            spread += list(sp.ravel())
        t = np.array
        self.bmin = mi.Point3f(*t(bmin, np.float32).T)
        self.bext = mi.Vector3f(*t(bext, np.float32).T)
        self.res = mi.Vector3i(*t(res, np.int32).T)
        self.offset = mi.UInt32(t(off, np.uint32))
        self.unbounded = mi.Bool(t(unb))
        self.data = mi.Float(t(data, np.float32))
        self.low = mi.Float(t(low, np.float32))
        self.spread = mi.Float(t(spread, np.float32))
        self.homogeneous = mi.Bool(t(homogeneous))
        self.tracked, self.closed_form = not all(homogeneous[1:]), any(homogeneous[1:])
        self.chromatic = chromatic


class Walk:
    """What a DDA walk along one ray reads of its lane's grid at every step, gathered once per ray:
    the resolution, the table offset, each axis' cell-crossing increment in t and step sign."""

    def __init__(self, tab, idx, d, bext, res, active):
        self.res = res
        self.offset = dr.gather(mi.UInt32, tab.offset, idx, active)
        self.dt = dr.abs(bext / (mi.Vector3f(res) * d))
        self.step = mi.Vector3i(dr.select(d > 0, 1, -1))


def dda_start(tab, idx, o, d, t0, active):
    """(cell, next axis-crossing distances, ``Walk``) of the point o + d·t0 (inside medium ``idx``)."""
    bmin = dr.gather(mi.Point3f, tab.bmin, idx, active)
    bext = dr.gather(mi.Vector3f, tab.bext, idx, active)
    ires = dr.gather(mi.Vector3i, tab.res, idx, active)
    res = mi.Vector3f(ires)
    unb = dr.gather(mi.Bool, tab.unbounded, idx, active)
    scale = res / bext
    u = (o + d * t0 - bmin) * scale
    cell = mi.Vector3i(dr.clip(dr.floor(u), 0, res - 1))
    dl = d * scale
    edge = mi.Vector3f(cell) + dr.select(dl > 0, 1.0, 0.0)
    t_next = dr.select(dl != 0, t0 + (edge - u) / dl, dr.inf)
    t_next = dr.select(unb, dr.inf, dr.maximum(t_next, t0))
    return cell, t_next, Walk(tab, idx, d, bext, ires, active)


def dda_majorant(tab, walk, cell, active, minorant=False):
    """Majorant of the cell (with ``minorant``: (majorant, per-channel minorant, spread))."""
    lin = walk.offset + mi.UInt32((cell.z * walk.res.y + cell.y) * walk.res.x + cell.x)
    maj = dr.gather(mi.Float, tab.data, lin, active)
    if not minorant:
        return maj
    return maj, dr.gather(mi.Spectrum, tab.low, lin, active), dr.gather(mi.Float, tab.spread, lin, active)


def dda_advance(walk, cell, t_next, cross, seg_end, t1):
    """After a lane crossed to the end of its cell (``cross``), step to the next cell.

    Returns (cell, t_next, alive): alive is False where the segment ended (t1
    reached) or the ray left the grid."""
    leave = cross & (seg_end >= t1)
    step = cross & ~leave
    c2, n2, inside = dda_step(walk, cell, t_next)
    return (dr.select(step, c2, cell), dr.select(step, n2, t_next),
            ~(leave | (cross & ~inside)))


def dda_step(walk, cell, t_next):
    """Advance to the next cell; returns (cell, t_next, inside grid)."""
    ax = t_next.x <= dr.minimum(t_next.y, t_next.z)
    ay = ~ax & (t_next.y <= t_next.z)
    az = ~ax & ~ay
    cell = mi.Vector3i(dr.select(ax, cell.x + walk.step.x, cell.x),
                       dr.select(ay, cell.y + walk.step.y, cell.y),
                       dr.select(az, cell.z + walk.step.z, cell.z))
    t_next = mi.Vector3f(dr.select(ax, t_next.x + walk.dt.x, t_next.x),
                         dr.select(ay, t_next.y + walk.dt.y, t_next.y),
                         dr.select(az, t_next.z + walk.dt.z, t_next.z))
    inside = dr.all((cell >= 0) & (cell < walk.res))
    return cell, t_next, inside


def dda_clip(tab, idx, o, d, tmax, active):
    """(valid, t0, t1): the ray interval [0, tmax] clipped to medium ``idx``'s box (unbounded: all)."""
    bmin = dr.gather(mi.Point3f, tab.bmin, idx, active)
    bmax = bmin + dr.gather(mi.Vector3f, tab.bext, idx, active)
    unb = dr.gather(mi.Bool, tab.unbounded, idx, active)
    rd = dr.rcp(dr.select(d == 0, 1.0, d))
    ta, tb = (bmin - o) * rd, (bmax - o) * rd
    inside = (o >= bmin) & (o <= bmax)
    lo = dr.select(d == 0, dr.select(inside, -dr.inf, dr.inf), dr.minimum(ta, tb))
    hi = dr.select(d == 0, dr.select(inside, dr.inf, -dr.inf), dr.maximum(ta, tb))
    t0 = dr.select(unb, 0.0, dr.maximum(dr.max(lo), 0.0))
    t1 = dr.select(unb, tmax, dr.minimum(dr.min(hi), tmax))
    return mi.Bool(active) & (t1 > t0), t0, t1
