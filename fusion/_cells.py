"""Compiled kernels of the fused cloud: a voxel hash with per-cell weighted moments.

Cells are keyed by their integer voxel coordinates packed into one int64 (21 bits per axis, offset so
that they are non-negative). Two levels, as in voxblox: a hash
table (linear probing, at most half full) maps a 4x4x4 block to its index, and ``block_cells[index]``
holds the slots of its 64 cells (-1 = no cell). The cells within a few rings of a cell lie in the 3x3x3
blocks around its own (for up to 4 rings): a refresh gathers them once per block, for all of its cells.
All functions are pure over the arrays they are given.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

# OpenMP first: numba tries TBB first and warns when the installed TBB is too old (as on Debian's).
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

_OFFSET = 1 << 20  # voxel coordinates in [-2^20, 2^20): +-10 km at 1 cm
_MASK = (1 << 21) - 1
EMPTY = -1

# Unique entries of a symmetric 3x3 matrix, in the order xx xy xz yy yz zz.
SYM_I = (0, 0, 0, 1, 1, 2)
SYM_J = (0, 1, 2, 1, 2, 2)


@njit(cache=True, inline="always")
def pack(ix: np.int64, iy: np.int64, iz: np.int64) -> np.int64:
    return ((ix + _OFFSET) << 42) | ((iy + _OFFSET) << 21) | (iz + _OFFSET)


@njit(cache=True, nogil=True)
def unpack(keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """(N,) packed keys -> (N, 3) voxel coordinates."""
    out = np.empty((keys.shape[0], 3), np.int64)
    for i in range(keys.shape[0]):
        k = keys[i]
        out[i, 0] = ((k >> 42) & _MASK) - _OFFSET
        out[i, 1] = ((k >> 21) & _MASK) - _OFFSET
        out[i, 2] = (k & _MASK) - _OFFSET
    return out


@njit(cache=True, inline="always")
def _split(key: np.int64) -> tuple[np.int64, np.int64]:
    """(block key, index 0..63 inside the 4x4x4 block) of a cell key."""
    ix = (key >> 42) & _MASK
    iy = (key >> 21) & _MASK
    iz = key & _MASK
    block = ((ix >> 2) << 38) | ((iy >> 2) << 19) | (iz >> 2)
    return block, ((ix & 3) << 4) | ((iy & 3) << 2) | (iz & 3)


@njit(cache=True, inline="always")
def _bucket(block: np.int64, mask: np.int64) -> np.int64:
    """murmur3's 64-bit finaliser: every bit of the block key reaches the low bits the mask keeps."""
    k = np.uint64(block)
    k ^= k >> np.uint64(33)
    k *= np.uint64(0xFF51AFD7ED558CCD)
    k ^= k >> np.uint64(33)
    k *= np.uint64(0xC4CEB9FE1A85EC53)
    k ^= k >> np.uint64(33)
    return np.int64(k & np.uint64(0x7FFFFFFFFFFFFFFF)) & mask


@njit(cache=True, inline="always")
def find_block(table_keys: NDArray[np.int64], table_blocks: NDArray[np.int32], block: np.int64) -> int:
    """Index of ``block`` in the block arrays, or -1."""
    mask = np.int64(table_keys.shape[0] - 1)
    b = _bucket(block, mask)
    while True:
        k = table_keys[b]
        if k == block:
            return int(table_blocks[b])
        if k == EMPTY:
            return -1
        b = (b + 1) & mask


@njit(cache=True, nogil=True)
def lookup(
    table_keys: NDArray[np.int64], table_blocks: NDArray[np.int32], block_cells: NDArray[np.int32], key: np.int64
) -> int:
    """Slot of the cell ``key``, or -1."""
    block, local = _split(key)
    index = find_block(table_keys, table_blocks, block)
    if index < 0:
        return -1
    return int(block_cells[index, local])


@njit(cache=True, nogil=True)
def rebuild_table(
    block_keys: NDArray[np.int64], n_blocks: int, capacity: int
) -> tuple[NDArray[np.int64], NDArray[np.int32]]:
    """Fresh (block keys, block indices) hash table of ``capacity`` (a power of two) buckets."""
    table_keys = np.full(capacity, EMPTY, np.int64)
    table_blocks = np.full(capacity, EMPTY, np.int32)
    mask = np.int64(capacity - 1)
    for index in range(n_blocks):
        b = _bucket(block_keys[index], mask)
        while table_keys[b] != EMPTY:
            b = (b + 1) & mask
        table_keys[b] = block_keys[index]
        table_blocks[b] = index
    return table_keys, table_blocks


@njit(cache=True, nogil=True)
def accumulate(
    points: NDArray[np.float64],
    covariances: NDArray[np.float64],
    weights: NDArray[np.float64],
    start: int,
    inv_voxel: float,
    frame: int,
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_keys: NDArray[np.int64],
    block_cells: NDArray[np.int32],
    n_blocks: int,
    cell_keys: NDArray[np.int64],
    n_cells: int,
    count: NDArray[np.int32],
    last_frame: NDArray[np.int32],
    w_sum: NDArray[np.float64],
    w2_sum: NDArray[np.float32],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    n_touched: int,
    normals: NDArray[np.float32],
    viewpoint: NDArray[np.float64],
    queued: NDArray[np.int8],
    pending: NDArray[np.int32],
    n_pending: int,
    record: bool,
    old: NDArray[np.float32],
) -> tuple[int, int, int, int, int]:
    """Add weighted observations points[start:] to their cells, inserting new cells and blocks.

    Returns (next point, n_blocks, n_cells, n_touched, n_pending); it stops early when the cell or block
    arrays are full (the caller grows them and calls again) and never lets the block table pass half full.
    covariances are (N, 3, 3); a cell keeps their unique entries xx xy xz yy yz zz, weighted, its observations'
    first moment about the cell's centre c, sum w (p - c) (``s1``: its digits kept far from the origin), and
    their scatter about their mean, sum w (p - mu)(p - mu)^T (``m2``, same order; updated as in West 1979, so
    that float32 keeps it without cancellation). last_frame marks the cells seen in this frame (n_touched counts
    them); when ``record``, a cell not queued yet (``queued`` 0: not touched since the last refresh that took it
    in) is appended to ``pending`` and marked, and its sums as they were then go to the same row of ``old`` (W,
    s1, m2, noise sum: what ``refresh_cells`` takes back out of its neighbours). A new cell's
    normal starts as the direction to the viewpoint, which gives the refreshed normal its side.
    """
    table_mask = np.int64(table_keys.shape[0] - 1)
    voxel = 1.0 / inv_voxel
    last_key = np.int64(EMPTY)
    slot = -1
    i = start
    while i < points.shape[0]:
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        ix, iy, iz = np.floor(x * inv_voxel), np.floor(y * inv_voxel), np.floor(z * inv_voxel)
        key = pack(np.int64(ix), np.int64(iy), np.int64(iz))
        if key != last_key:  # neighbouring pixels usually share a cell
            block, local = _split(key)
            b = _bucket(block, table_mask)
            index = -1
            while True:
                k = table_keys[b]
                if k == block:
                    index = table_blocks[b]
                    break
                if k == EMPTY:
                    break
                b = (b + 1) & table_mask
            if index < 0:
                if n_blocks >= block_keys.shape[0] or 2 * (n_blocks + 1) > table_keys.shape[0]:
                    return i, n_blocks, n_cells, n_touched, n_pending
                index = n_blocks
                n_blocks += 1
                table_keys[b] = block
                table_blocks[b] = index
                block_keys[index] = block
            slot = block_cells[index, local]
            if slot < 0:
                if n_cells >= cell_keys.shape[0]:
                    return i, n_blocks, n_cells, n_touched, n_pending
                slot = n_cells
                n_cells += 1
                block_cells[index, local] = slot
                cell_keys[slot] = key
                dx, dy, dz = viewpoint[0] - x, viewpoint[1] - y, viewpoint[2] - z
                norm = np.sqrt(dx * dx + dy * dy + dz * dz)
                if norm > 0:
                    normals[slot, 0], normals[slot, 1], normals[slot, 2] = dx / norm, dy / norm, dz / norm
            last_key = key
        if last_frame[slot] != frame:
            seen = last_frame[slot]
            last_frame[slot] = frame
            n_touched += 1
            if record and queued[slot] == 0:  # first touched since the last refresh that took it in
                if n_pending >= pending.shape[0]:
                    last_frame[slot] = seen  # not counted yet: counted again when called again
                    n_touched -= 1
                    return i, n_blocks, n_cells, n_touched, n_pending
                queued[slot] = 1
                pending[n_pending] = slot
                was = old[n_pending]
                was[0] = w_sum[slot]
                for k in range(3):
                    was[1 + k] = s1[slot, k]
                for k in range(6):
                    was[4 + k] = m2[slot, k]
                    was[10 + k] = omega[slot, k]
                n_pending += 1
        w = weights[i]
        count[slot] += 1
        w0 = w_sum[slot]
        w_sum[slot] = w0 + w
        w2_sum[slot] += w * w
        ex, ey, ez = x - (ix + 0.5) * voxel, y - (iy + 0.5) * voxel, z - (iz + 0.5) * voxel
        if w > 0:
            # the scatter about the running mean (West's weighted update: no cancellation in float32)
            inv = 1.0 / w0 if w0 > 0 else 0.0
            dx, dy, dz = ex - s1[slot, 0] * inv, ey - s1[slot, 1] * inv, ez - s1[slot, 2] * inv
            g = w * w0 / (w0 + w)
            m2[slot, 0] += g * dx * dx
            m2[slot, 1] += g * dx * dy
            m2[slot, 2] += g * dx * dz
            m2[slot, 3] += g * dy * dy
            m2[slot, 4] += g * dy * dz
            m2[slot, 5] += g * dz * dz
            s1[slot, 0] += w * ex
            s1[slot, 1] += w * ey
            s1[slot, 2] += w * ez
        omega[slot, 0] += w * covariances[i, 0, 0]
        omega[slot, 1] += w * covariances[i, 0, 1]
        omega[slot, 2] += w * covariances[i, 0, 2]
        omega[slot, 3] += w * covariances[i, 1, 1]
        omega[slot, 4] += w * covariances[i, 1, 2]
        omega[slot, 5] += w * covariances[i, 2, 2]
        i += 1
    return i, n_blocks, n_cells, n_touched, n_pending


_BLOCK_BITS = (1 << 19) - 1


@njit(cache=True, inline="always")
def _block_coordinates(block: np.int64) -> tuple[np.int64, np.int64, np.int64]:
    """The (offset) block coordinates of a block key (``_split``'s packing)."""
    return block >> 38, (block >> 19) & _BLOCK_BITS, block & _BLOCK_BITS


@njit(cache=True, inline="always")
def _cell_coordinates(key: np.int64) -> tuple[np.int64, np.int64, np.int64]:
    """The (offset) voxel coordinates of a cell key."""
    return (key >> 42) & _MASK, (key >> 21) & _MASK, key & _MASK


@njit(cache=True, inline="always")
def _smallest_eigenpair(
    a: float, b: float, c: float, d: float, e: float, f: float
) -> tuple[float, float, float, float, float, float]:
    """Eigenvalues (ascending) of [[a b c] [b d e] [c e f]] and the unit eigenvector of the smallest.

    Closed form (trigonometric); the eigenvector is the largest cross product of two rows of C - l I.
    """
    p1 = b * b + c * c + e * e
    q = (a + d + f) / 3.0
    p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1
    if p2 <= 1e-300:
        return q, q, q, 0.0, 0.0, 1.0
    p = np.sqrt(p2 / 6.0)
    ba, bd, bf = (a - q) / p, (d - q) / p, (f - q) / p
    bb, bc, be = b / p, c / p, e / p
    r = 0.5 * (ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc))
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l_mid = 3.0 * q - l_max - l_min
    r0 = (a - l_min, b, c)
    r1 = (b, d - l_min, e)
    r2 = (c, e, f - l_min)
    best = 0.0
    nx, ny, nz = 0.0, 0.0, 1.0
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):
        cx = u[1] * v[2] - u[2] * v[1]
        cy = u[2] * v[0] - u[0] * v[2]
        cz = u[0] * v[1] - u[1] * v[0]
        norm = cx * cx + cy * cy + cz * cz
        if norm > best:
            best = norm
            nx, ny, nz = cx, cy, cz
    if best > 0:
        s = 1.0 / np.sqrt(best)
        nx, ny, nz = nx * s, ny * s, nz * s
    return l_min, l_mid, l_max, nx, ny, nz


SUMS = 10  # a cell's kernel sums about its centre: K, B (3), A (6; with noise, Eq. 8's noise terms included)
_ROW = 3 + SUMS  # a sender's terms: its mean (3), then its weighted sums (SUMS), all about the refresh's anchor
_PHI_STEPS = 4096  # samples of exp(-t) on [0, cutoff^2]: linear interpolation errs by < 1e-6 of phi(0)


@njit(cache=True, nogil=True)
def phi_table(cutoff: float) -> NDArray[np.float64]:
    """exp(-t) at ``_PHI_STEPS + 1`` even steps of t = d^2 / sigma^2 over [0, cutoff^2] (Eq. 11), plus a guard."""
    top = cutoff * cutoff
    table = np.empty(_PHI_STEPS + 2)
    for k in range(_PHI_STEPS + 2):
        table[k] = np.exp(-top * k / _PHI_STEPS)
    return table


@njit(cache=True, inline="always")
def _terms(
    out: NDArray[np.float64],
    w: float,
    vx: float,
    vy: float,
    vz: float,
    scatter: NDArray[Any],
    om: NDArray[Any],
    ex: float,
    ey: float,
    ez: float,
    with_noise: bool,
    inv_s2: float,
) -> None:
    """A sender's terms into ``out`` (``_ROW``): from its weight w, its mean's offset v from its centre, the
    scatter of its observations about their mean, its noise sum om and its centre's offset e from the anchor:
    its mean d = e + v relative to the anchor, then K = f W, B = f W d and A = f (scatter + W d d^T), with noise
    (Eq. 8) A += f om and f = exp(-tr Omega-bar_c / sigma^2) of Eq. 7's phi (else 1). w = 0: no terms."""
    if not w > 0:
        out[3] = 0.0
        out[0] = out[1] = out[2] = 1e30  # far from every cell (finite: the refresh runs with fastmath)
        return
    f = np.exp(-(om[0] + om[3] + om[5]) / w * inv_s2) if with_noise else 1.0
    dx, dy, dz = ex + vx, ey + vy, ez + vz
    out[0], out[1], out[2] = dx, dy, dz
    fw = f * w
    out[3] = fw
    out[4], out[5], out[6] = fw * dx, fw * dy, fw * dz
    out[7] = f * scatter[0] + fw * dx * dx
    out[8] = f * scatter[1] + fw * dx * dy
    out[9] = f * scatter[2] + fw * dx * dz
    out[10] = f * scatter[3] + fw * dy * dy
    out[11] = f * scatter[4] + fw * dy * dz
    out[12] = f * scatter[5] + fw * dz * dz
    if with_noise:
        for k in range(6):
            out[7 + k] += f * om[k]


@njit(cache=True, inline="always")
def _cell_terms(
    slot: int,
    anchor: NDArray[np.int64],
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    voxel: float,
    with_noise: bool,
    inv_s2: float,
    out: NDArray[np.float64],
) -> None:
    """The terms of the cell ``slot`` as it is now (``_terms``)."""
    ix, iy, iz = _cell_coordinates(cell_keys[slot])
    w = w_sum[slot]
    inv_w = 1.0 / w if w > 0 else 0.0
    vx, vy, vz = s1[slot, 0] * inv_w, s1[slot, 1] * inv_w, s1[slot, 2] * inv_w
    ex, ey, ez = (ix - anchor[0]) * voxel, (iy - anchor[1]) * voxel, (iz - anchor[2]) * voxel
    _terms(out, w, vx, vy, vz, m2[slot], omega[slot], ex, ey, ez, with_noise, inv_s2)


@njit(cache=True, inline="always")
def _old_terms(
    slot: int,
    was: NDArray[np.float32],
    anchor: NDArray[np.int64],
    cell_keys: NDArray[np.int64],
    voxel: float,
    with_noise: bool,
    inv_s2: float,
    out: NDArray[np.float64],
) -> None:
    """The terms of the cell ``slot`` as they were when it was queued (``was``: its row of ``old``)."""
    ix, iy, iz = _cell_coordinates(cell_keys[slot])
    ex, ey, ez = (ix - anchor[0]) * voxel, (iy - anchor[1]) * voxel, (iz - anchor[2]) * voxel
    w0 = np.float64(was[0])
    inv_w = 1.0 / w0 if w0 > 0 else 0.0
    vx, vy, vz = was[1] * inv_w, was[2] * inv_w, was[3] * inv_w
    _terms(out, w0, vx, vy, vz, was[4:10], was[10:16], ex, ey, ez, with_noise, inv_s2)


@njit(cache=True, nogil=True)
def _pending_terms(
    pending: NDArray[np.int32],
    old: NDArray[np.float32],
    anchor: NDArray[np.int64],
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    voxel: float,
    with_noise: bool,
    inv_s2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each pending cell's terms now and as they were at the last refresh (``old``; none for a cell new since)."""
    n = pending.shape[0]
    now = np.empty((n, _ROW))
    before = np.empty((n, _ROW))
    for r in range(n):  # cheap: a parallel loop here would cost its own compile time at every cold start
        slot = pending[r]
        _cell_terms(slot, anchor, cell_keys, w_sum, s1, m2, omega, voxel, with_noise, inv_s2, now[r])
        _old_terms(slot, old[r], anchor, cell_keys, voxel, with_noise, inv_s2, before[r])
    return now, before


@njit(cache=True, nogil=True)
def _group_pending(
    pending: NDArray[np.int32],
    cell_keys: NDArray[np.int64],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    n_blocks: int,
) -> tuple[NDArray[np.int64], NDArray[np.int32]]:
    """The pending rows grouped by block: block b's are ``rows[starts[b]:starts[b + 1]]``."""
    block_of = np.empty(pending.shape[0], np.int32)
    starts = np.zeros(n_blocks + 1, np.int64)
    for r in range(pending.shape[0]):
        block, _ = _split(cell_keys[pending[r]])
        block_of[r] = find_block(table_keys, table_blocks, block)
        starts[block_of[r] + 1] += 1
    for b in range(n_blocks):
        starts[b + 1] += starts[b]
    fill = starts[:-1].copy()
    rows = np.empty(pending.shape[0], np.int32)
    for r in range(pending.shape[0]):
        rows[fill[block_of[r]]] = r
        fill[block_of[r]] += 1
    return starts, rows


@njit(cache=True, nogil=True)
def _dirty_blocks(
    pending_starts: NDArray[np.int64],
    block_keys: NDArray[np.int64],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    n_blocks: int,
    span: int,
) -> NDArray[np.int32]:
    """Indices of the blocks within ``span`` blocks of a block holding a pending cell, each once."""
    mark = np.zeros(n_blocks, np.bool_)
    width = 2 * span + 1
    near = np.empty(width**3, np.int64)
    corner = np.empty((width**3, 3), np.int64)
    for b in range(n_blocks):
        if pending_starts[b + 1] == pending_starts[b]:
            continue
        bx, by, bz = _block_coordinates(block_keys[b])
        for k in range(_near_blocks(bx, by, bz, span, table_keys, table_blocks, near, corner)):
            mark[near[k]] = True
    return np.flatnonzero(mark).astype(np.int32)


@njit(cache=True, inline="always")
def _gap(q: float, low: float) -> float:
    """Distance from q to the interval [low, low + 4) (a block's extent in cells along one axis)."""
    if q < low:
        return low - q
    if q > low + 4.0:
        return q - low - 4.0
    return 0.0


@njit(cache=True, inline="always")
def _span_gap(x: int) -> float:
    """Gap in cells between the cell at x (its extent [x, x + 1)) and a block's extent [0, 4)."""
    if x < 0:
        return float(-x - 1)
    if x > 3:
        return float(x - 4)
    return 0.0


@njit(cache=True, inline="always")
def _add(row: NDArray[np.float64], sign: float, qx: float, qy: float, qz: float, limit: float, inv_s2: float,
         table: NDArray[np.float64], steps: float, total: NDArray[np.float64]) -> None:  # fmt: skip
    """total += sign * phi(|mean - q|) * the row's sums, when the row's mean lies within sqrt(limit) of q."""
    dx, dy, dz = row[0] - qx, row[1] - qy, row[2] - qz
    d2 = dx * dx + dy * dy + dz * dz
    if d2 > limit:
        return
    u = d2 * inv_s2 * steps
    k = int(u)
    phi = sign * (table[k] + (u - k) * (table[k + 1] - table[k]))
    for j in range(SUMS):
        total[j] += phi * row[3 + j]


@njit(cache=True, inline="always")
def _near_blocks(
    bx: np.int64,
    by: np.int64,
    bz: np.int64,
    span: int,
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    near: NDArray[np.int64],
    corner: NDArray[np.int64],
) -> int:
    """The blocks holding cells within ``span`` blocks of block (bx, by, bz): their indices into ``near``, their
    corners (offset cell coordinates) into ``corner``; returns how many."""
    n_near = 0
    for a in range(-span, span + 1):
        for e in range(-span, span + 1):
            for c in range(-span, span + 1):
                found = find_block(table_keys, table_blocks, ((bx + a) << 38) | ((by + e) << 19) | (bz + c))
                if found >= 0:
                    near[n_near] = found
                    corner[n_near, 0], corner[n_near, 1] = (bx + a) * 4, (by + e) * 4
                    corner[n_near, 2] = (bz + c) * 4
                    n_near += 1
    return n_near


@njit(cache=True, inline="always")
def _gather_senders(
    bx: np.int64,
    by: np.int64,
    bz: np.int64,
    near: NDArray[np.int64],
    corner: NDArray[np.int64],
    n_near: int,
    block_cells: NDArray[np.int32],
    limit_cells: float,
    deferred_row: NDArray[np.int32],
    deferred_old: NDArray[np.float32],
    anchor: NDArray[np.int64],
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    voxel: float,
    with_noise: bool,
    inv_s2: float,
    rows: NDArray[np.float64],
    segment: NDArray[np.int64],
) -> None:
    """The terms (``_cell_terms``; a deferred sender's as it was queued, ``_old_terms``) of the near blocks' cells
    whose extent comes within the cutoff of block (bx, by, bz)'s extent: near block k's in rows[segment[k]:
    segment[k + 1]]. An empty ``deferred_row``: none is deferred."""
    m = 0
    any_deferred = deferred_row.shape[0] > 0
    for k in range(n_near):
        ox, oy, oz = corner[k, 0] - bx * 4, corner[k, 1] - by * 4, corner[k, 2] - bz * 4
        for j in range(64):
            sender = block_cells[near[k], j]
            if sender < 0:
                continue
            gx = _span_gap(ox + (j >> 4))
            gy = _span_gap(oy + ((j >> 2) & 3))
            gz = _span_gap(oz + (j & 3))
            if gx * gx + gy * gy + gz * gz > limit_cells:
                continue
            row = deferred_row[sender] if any_deferred else -1
            if row >= 0:
                _old_terms(sender, deferred_old[row], anchor, cell_keys, voxel, with_noise, inv_s2, rows[m])
            else:
                _cell_terms(sender, anchor, cell_keys, w_sum, s1, m2, omega, voxel, with_noise, inv_s2, rows[m])
            m += 1
        segment[k + 1] = m


@njit(cache=True, inline="always")
def _fresh_total(
    cx: float,
    cy: float,
    cz: float,
    qx: float,
    qy: float,
    qz: float,
    corner: NDArray[np.int64],
    n_near: int,
    segment: NDArray[np.int64],
    rows: NDArray[np.float64],
    limit_cells: float,
    limit: float,
    inv_s2: float,
    table: NDArray[np.float64],
    steps: float,
    total: NDArray[np.float64],
) -> None:
    """total = the kernel sums about the anchor, at the cell whose centre is (cx, cy, cz) in cells (q in metres
    from the anchor), over every gathered sender (``_gather_senders``)."""
    total[:] = 0.0
    for k in range(n_near):
        gx, gy, gz = _gap(cx, corner[k, 0]), _gap(cy, corner[k, 1]), _gap(cz, corner[k, 2])
        if gx * gx + gy * gy + gz * gz > limit_cells:
            continue  # no mean in that block can lie within the kernel's cutoff
        for t in range(segment[k], segment[k + 1]):
            _add(rows[t], 1.0, qx, qy, qz, limit, inv_s2, table, steps, total)


@njit(cache=True, inline="always")
def _about_centre(
    total: NDArray[np.float64], qx: float, qy: float, qz: float
) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """The sums about the anchor moved to the cell's centre q (metres from the anchor): p - x_i = (p - anchor) - q."""
    k_w = total[0]
    return (
        k_w,
        total[1] - k_w * qx,
        total[2] - k_w * qy,
        total[3] - k_w * qz,
        total[4] - 2.0 * qx * total[1] + k_w * qx * qx,
        total[5] - qx * total[2] - qy * total[1] + k_w * qx * qy,
        total[6] - qx * total[3] - qz * total[1] + k_w * qx * qz,
        total[7] - 2.0 * qy * total[2] + k_w * qy * qy,
        total[8] - qy * total[3] - qz * total[2] + k_w * qy * qz,
        total[9] - 2.0 * qz * total[3] + k_w * qz * qz,
    )


@njit(cache=True, nogil=True, parallel=True, fastmath=True, error_model="numpy")
def refresh_cells(
    new_from: int,
    rebuild: bool,
    pending: NDArray[np.int32],
    old: NDArray[np.float32],
    deferred_row: NDArray[np.int32],
    deferred_old: NDArray[np.float32],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_keys: NDArray[np.int64],
    block_cells: NDArray[np.int32],
    n_blocks: int,
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    voxel: float,
    sigma: float,
    cutoff: float,
    with_noise: bool,
    sums: NDArray[np.float32],
    normals: NDArray[np.float32],
    variation: NDArray[np.float32],
) -> int:
    """Bring the kernel sums of the cells that senders touched since the last refresh can reach up to date, then
    their C_i (Eq. 3, or C-bar_i of Eq. 8 when with_noise) and lambda_i (Sec. 3.2); returns how many.

    A cell i keeps, about its centre x_i, the sums over the cells c whose mean mu_c lies within ``cutoff * sigma``
    of x_i of phi_c * (W_c, sum_j w_j (p_j - x_i), sum_j w_j (p_j - x_i)(p_j - x_i)^T, sum_j w_j Omega_j), with
    phi_c = exp(-|mu_c - x_i|^2 / sigma^2) (Eq. 11), times exp(-tr Omega-bar_c / sigma^2) with noise (Eq. 7's
    phi, Omega-bar_c the cell's mean observation noise). They are linear in the senders' moments, so a refresh
    adds, for each pending sender c (``pending``; ``old`` holds its W, sum w (p - c), M2 and noise sum as they
    were), its terms now minus its terms then; a cell new since (slot >= ``new_from``, or every cell in the
    cloud when ``rebuild``) sums every sender afresh. C_i about the cell's mean mu_i follows exactly
    (``_statistics``). A cell is refreshed when a block holding a pending sender lies within the kernel's cutoff
    of its centre; blocks run in parallel, and each visits the blocks around it once for all of its cells.

    Deferred senders (queued but left for a later refresh: ``deferred_row[slot]`` is their row of
    ``deferred_old``, -1 for every other cell) are in no cell's sums with their changes yet: a cell summing
    afresh takes their terms as they were when queued, so that the refresh that takes them in adds their change
    exactly once.
    """
    # a cell's centre lies 0.5..3.5 cells into its block: the blocks s away start >= 4 s - 3.5 cells from it
    span = int((cutoff * sigma / voxel + 3.5) // 4)
    width = 2 * span + 1
    inv_s2 = 1.0 / (sigma * sigma)
    limit = cutoff * cutoff * sigma * sigma
    limit_cells = limit / (voxel * voxel)
    table = phi_table(cutoff)
    steps = _PHI_STEPS / (cutoff * cutoff)
    # the anchor: the first block's corner, in offset cell coordinates (all terms are about it during this call)
    pending_starts, pending_rows = _group_pending(pending, cell_keys, table_keys, table_blocks, n_blocks)
    if rebuild:
        blocks = np.arange(n_blocks).astype(np.int32)
    else:
        blocks = _dirty_blocks(pending_starts, block_keys, table_keys, table_blocks, n_blocks, span)
    if blocks.shape[0] == 0:
        return 0
    anchor = np.empty(3, np.int64)
    bx0, by0, bz0 = _block_coordinates(block_keys[blocks[0]])
    anchor[0], anchor[1], anchor[2] = bx0 * 4, by0 * 4, bz0 * 4
    # the pending cells' terms in block order: each block's are contiguous
    now, before = _pending_terms(
        pending[pending_rows], old[pending_rows], anchor, cell_keys, w_sum, s1, m2, omega, voxel, with_noise, inv_s2
    )
    done = np.zeros(blocks.shape[0], np.int64)
    for g in prange(blocks.shape[0]):
        index = blocks[g]
        bx, by, bz = _block_coordinates(block_keys[index])
        near = np.full(width**3, -1, np.int64)
        corner = np.empty((width**3, 3), np.int64)
        n_near = _near_blocks(bx, by, bz, span, table_keys, table_blocks, near, corner)
        total = np.empty(SUMS)
        # a block with a cell new since the last refresh: every sender's terms, gathered once per neighbour block
        any_fresh = rebuild
        for local in range(64):
            slot = block_cells[index, local]
            any_fresh = any_fresh or slot >= new_from
        segment = np.zeros(n_near + 1, np.int64)
        rows = np.empty((64 * n_near if any_fresh else 0, _ROW))
        if any_fresh:
            _gather_senders(
                bx, by, bz, near, corner, n_near, block_cells, limit_cells, deferred_row, deferred_old, anchor,
                cell_keys, w_sum, s1, m2, omega, voxel, with_noise, inv_s2, rows, segment,
            )  # fmt: skip
        for local in range(64):
            slot = block_cells[index, local]
            if slot < 0:
                continue
            fresh = rebuild or slot >= new_from
            ix, iy, iz = _cell_coordinates(cell_keys[slot])
            # the cell's centre, in cells from the anchor and in metres
            cx, cy, cz = ix + 0.5, iy + 0.5, iz + 0.5
            qx, qy, qz = (ix - anchor[0]) * voxel, (iy - anchor[1]) * voxel, (iz - anchor[2]) * voxel
            if fresh:
                _fresh_total(cx, cy, cz, qx, qy, qz, corner, n_near, segment, rows, limit_cells, limit, inv_s2,
                             table, steps, total)  # fmt: skip
            else:
                total[:] = 0.0
                reached = False
                for k in range(n_near):
                    gx, gy, gz = _gap(cx, corner[k, 0]), _gap(cy, corner[k, 1]), _gap(cz, corner[k, 2])
                    if gx * gx + gy * gy + gz * gz > limit_cells:
                        continue  # no mean in that block can lie within the kernel's cutoff
                    other = near[k]
                    for t in range(pending_starts[other], pending_starts[other + 1]):
                        reached = True
                        _add(now[t], 1.0, qx, qy, qz, limit, inv_s2, table, steps, total)
                        _add(before[t], -1.0, qx, qy, qz, limit, inv_s2, table, steps, total)
                if not reached:
                    continue
            moved = _about_centre(total, qx, qy, qz)
            s = sums[slot]
            for j in range(SUMS):
                s[j] = moved[j] if fresh else s[j] + moved[j]
            _statistics(slot, s, w_sum, s1, omega, inv_s2, with_noise, normals, variation)
            done[g] += 1
    return int(done.sum())


@njit(cache=True, inline="always")
def _local_covariance(
    slot: int,
    s: NDArray[np.float32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    omega: NDArray[np.float32],
    inv_s2: float,
    with_noise: bool,
) -> tuple[float, float, float, float, float, float, float]:
    """C_i about the cell's mean mu_i (xx xy xz yy yz zz) from its kernel sums about its centre x_i, and the
    factor exp(-tr Omega-bar_i / sigma^2) of Eq. 7's phi that scales all of it (1 without noise): with
    v = mu_i - x_i, C_i = A - B v^T - v B^T + K v v^T (+ K Omega-bar_i with noise, Eq. 8; A holds the rest)."""
    inv_w = 1.0 / w_sum[slot]
    vx, vy, vz = s1[slot, 0] * inv_w, s1[slot, 1] * inv_w, s1[slot, 2] * inv_w
    k_w, bx, by, bz = np.float64(s[0]), np.float64(s[1]), np.float64(s[2]), np.float64(s[3])
    c0 = s[4] - 2.0 * vx * bx + k_w * vx * vx
    c1 = s[5] - vx * by - vy * bx + k_w * vx * vy
    c2 = s[6] - vx * bz - vz * bx + k_w * vx * vz
    c3 = s[7] - 2.0 * vy * by + k_w * vy * vy
    c4 = s[8] - vy * bz - vz * by + k_w * vy * vz
    c5 = s[9] - 2.0 * vz * bz + k_w * vz * vz
    scale = 1.0
    if with_noise:
        f = k_w * inv_w
        c0 += f * omega[slot, 0]
        c1 += f * omega[slot, 1]
        c2 += f * omega[slot, 2]
        c3 += f * omega[slot, 3]
        c4 += f * omega[slot, 4]
        c5 += f * omega[slot, 5]
        scale = np.exp(-(omega[slot, 0] + omega[slot, 3] + omega[slot, 5]) * inv_w * inv_s2)
    return c0, c1, c2, c3, c4, c5, scale


@njit(cache=True, inline="always")
def _statistics(
    slot: int,
    s: NDArray[np.float32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    omega: NDArray[np.float32],
    inv_s2: float,
    with_noise: bool,
    normals: NDArray[np.float32],
    variation: NDArray[np.float32],
) -> None:
    """The cell's normal and lambda_i (Sec. 3.2) from C_i; the normal keeps the side of its previous value."""
    lam, nx, ny, nz = _variation_and_normal(slot, s, w_sum, s1, omega, inv_s2, with_noise)
    ox, oy, oz = normals[slot, 0], normals[slot, 1], normals[slot, 2]
    if nx * ox + ny * oy + nz * oz < 0:
        nx, ny, nz = -nx, -ny, -nz
    normals[slot, 0], normals[slot, 1], normals[slot, 2] = nx, ny, nz
    variation[slot] = lam


@njit(cache=True, inline="always")
def _variation_and_normal(
    slot: int,
    s: NDArray[np.float32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    omega: NDArray[np.float32],
    inv_s2: float,
    with_noise: bool,
) -> tuple[float, float, float, float]:
    """lambda_i = l0 / (l0 + l1 + l2) of C_i (Sec. 3.2; at most 1/3) and the unit eigenvector of l0 (either side)."""
    c0, c1, c2, c3, c4, c5, _ = _local_covariance(slot, s, w_sum, s1, omega, inv_s2, with_noise)
    l0, l1, l2, nx, ny, nz = _smallest_eigenpair(c0, c1, c2, c3, c4, c5)
    total = l0 + l1 + l2
    return (min(max(l0, 0.0) / total, 1.0 / 3.0) if total > 0 else 1.0 / 3.0), nx, ny, nz


@njit(cache=True, nogil=True, parallel=True, fastmath=True, error_model="numpy")
def sample_variation(
    blocks: NDArray[np.int32],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_keys: NDArray[np.int64],
    block_cells: NDArray[np.int32],
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    voxel: float,
    sigma: float,
    cutoff: float,
    with_noise: bool,
) -> NDArray[np.float32]:
    """(B, 64) lambda_i (Sec. 3.2; of C-bar_i, Eq. 8, when with_noise) of the cells of the given blocks, from every
    cell's moments as they are now: each cell's kernel sums are taken afresh over the cells within the cutoff, as
    ``refresh_cells`` takes those of a cell new since the last refresh (about the block's own corner here); NaN
    where a block has no cell. Nothing is written: the cells' own statistics stay as their last refresh left them.
    """
    span = int((cutoff * sigma / voxel + 3.5) // 4)
    width = 2 * span + 1
    inv_s2 = 1.0 / (sigma * sigma)
    limit = cutoff * cutoff * sigma * sigma
    limit_cells = limit / (voxel * voxel)
    table = phi_table(cutoff)
    steps = _PHI_STEPS / (cutoff * cutoff)
    out = np.full((blocks.shape[0], 64), np.nan, np.float32)
    no_deferred_row = np.empty(0, np.int32)
    no_deferred_old = np.empty((0, 16), np.float32)
    for g in prange(blocks.shape[0]):
        index = blocks[g]
        bx, by, bz = _block_coordinates(block_keys[index])
        anchor = np.empty(3, np.int64)
        anchor[0], anchor[1], anchor[2] = bx * 4, by * 4, bz * 4
        near = np.full(width**3, -1, np.int64)
        corner = np.empty((width**3, 3), np.int64)
        n_near = _near_blocks(bx, by, bz, span, table_keys, table_blocks, near, corner)
        segment = np.zeros(n_near + 1, np.int64)
        rows = np.empty((64 * n_near, _ROW))
        _gather_senders(
            bx, by, bz, near, corner, n_near, block_cells, limit_cells, no_deferred_row, no_deferred_old, anchor,
            cell_keys, w_sum, s1, m2, omega, voxel, with_noise, inv_s2, rows, segment,
        )  # fmt: skip
        total = np.empty(SUMS)
        row = np.empty(SUMS, np.float32)  # the sums as a refresh stores them
        for local in range(64):
            slot = block_cells[index, local]
            if slot < 0:
                continue
            ix, iy, iz = _cell_coordinates(cell_keys[slot])
            qx, qy, qz = (ix - anchor[0]) * voxel, (iy - anchor[1]) * voxel, (iz - anchor[2]) * voxel
            _fresh_total(ix + 0.5, iy + 0.5, iz + 0.5, qx, qy, qz, corner, n_near, segment, rows, limit_cells, limit,
                         inv_s2, table, steps, total)  # fmt: skip
            moved = _about_centre(total, qx, qy, qz)
            for j in range(SUMS):
                row[j] = moved[j]
            out[g, local] = _variation_and_normal(slot, row, w_sum, s1, omega, inv_s2, with_noise)[0]
    return out


@njit(cache=True, nogil=True)
def local_covariances(
    n: int,
    sums: NDArray[np.float32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    omega: NDArray[np.float32],
    sigma: float,
    with_noise: bool,
) -> NDArray[np.float32]:
    """(n, 6) C_i (Eq. 3) or C-bar_i (Eq. 8) of the first n cells, from their kernel sums as last refreshed."""
    out = np.empty((n, 6), np.float32)
    inv_s2 = 1.0 / (sigma * sigma)
    for slot in range(n):
        c0, c1, c2, c3, c4, c5, scale = _local_covariance(slot, sums[slot], w_sum, s1, omega, inv_s2, with_noise)
        out[slot, 0], out[slot, 1], out[slot, 2] = scale * c0, scale * c1, scale * c2
        out[slot, 3], out[slot, 4], out[slot, 5] = scale * c3, scale * c4, scale * c5
    return out


@njit(cache=True, nogil=True)
def prepare_frame(
    points: NDArray[np.float64],
    cov: NDArray[np.float64],
    confidence: NDArray[np.float64],
    fidelity: bool,
    reference_variance: float,
    weights: NDArray[np.float64],
) -> tuple[int, int]:
    """Validate a frame and fill its fidelity weights in one pass; (index, problem) of the first bad row or (-1, 0).

    Problems: 1 point not finite, 2 covariance not finite, 3 not symmetric, 4 not PSD (all principal minors
    >= -1e-9 * scale^k), 5 zero noise with fidelity weights on, 6 confidence outside [0, 1].
    weights = confidence * reference_variance / (tr Omega / 3) with fidelity, else 1.
    """
    for i in range(points.shape[0]):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1]) and np.isfinite(points[i, 2])):
            return i, 1
        scale = 0.0
        for r in range(3):
            for q in range(3):
                v = cov[i, r, q]
                if not np.isfinite(v):
                    return i, 2
                scale = max(scale, abs(v))
        tol = 1e-9 * max(scale, 1e-300)
        if abs(cov[i, 0, 1] - cov[i, 1, 0]) > tol or abs(cov[i, 0, 2] - cov[i, 2, 0]) > tol:
            return i, 3
        if abs(cov[i, 1, 2] - cov[i, 2, 1]) > tol:
            return i, 3
        a, b, c = cov[i, 0, 0], cov[i, 0, 1], cov[i, 0, 2]
        d, e, f = cov[i, 1, 1], cov[i, 1, 2], cov[i, 2, 2]
        tol2 = tol * scale
        det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        if a < -tol or d < -tol or f < -tol:
            return i, 4
        if a * d - b * b < -tol2 or a * f - c * c < -tol2 or d * f - e * e < -tol2 or det < -tol2 * scale:
            return i, 4
        conf = confidence[i]
        if not (0.0 <= conf <= 1.0):
            return i, 6
        if fidelity:
            trace = a + d + f
            if not trace > 0:
                return i, 5
            weights[i] = max(conf * reference_variance * 3.0 / trace, 1e-12)
        else:
            weights[i] = 1.0
    return -1, 0


@njit(cache=True, nogil=True)
def surface_arrays(
    n: int,
    keys: NDArray[np.int64],
    s1: NDArray[np.float64],
    w: NDArray[np.float64],
    w2: NDArray[np.float32],
    omega: NDArray[np.float32],
    normals: NDArray[np.float32],
    voxel: float,
) -> tuple[NDArray[np.float64], NDArray[np.float32], NDArray[np.float32]]:
    """Of the first ``n`` cells, in one pass: positions (n, 3), the cell's centre plus the mean offset s1 / W of its
    observations; a copy of the normals (n, 3); covariance6 (n, 6), the noise covariance of the fused position
    (sum w Omega / W) (sum w^2 / W^2) (``FusedCloud.snapshot``'s, rounded the same way)."""
    positions = np.empty((n, 3))
    unit = np.empty((n, 3), np.float32)
    covariance6 = np.empty((n, 6), np.float32)
    for i in range(n):
        k = keys[i]
        positions[i, 0] = (np.float64(((k >> 42) & _MASK) - _OFFSET) + 0.5) * voxel + s1[i, 0] / w[i]
        positions[i, 1] = (np.float64(((k >> 21) & _MASK) - _OFFSET) + 0.5) * voxel + s1[i, 1] / w[i]
        positions[i, 2] = (np.float64((k & _MASK) - _OFFSET) + 0.5) * voxel + s1[i, 2] / w[i]
        effective = np.float64(np.float32(np.float64(w2[i]) / (w[i] * w[i])))
        for a in range(3):
            unit[i, a] = normals[i, a]
        for a in range(6):
            covariance6[i, a] = np.float32((np.float64(omega[i, a]) / w[i]) * effective)
    return positions, unit, covariance6


@njit(cache=True, nogil=True)
def moment_change(
    slots: NDArray[np.int32],
    old: NDArray[np.float32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float32],
    omega: NDArray[np.float32],
    sigma: float,
) -> NDArray[np.float64]:
    """(P,) how much each queued cell ``slots[i]`` moved since it was queued with ``old[i]`` (W, sum w (p - c) (3),
    M2 (6), Omega (6)): the largest of its weight's relative growth, its mean's shift over sigma, and the changes of
    its spread (tr M2 / W) and of its mean noise (tr Omega / W) over sigma^2; 1 for a cell new since (W then 0)."""
    out = np.empty(slots.shape[0])
    s2 = sigma * sigma
    for i in range(slots.shape[0]):
        cell = slots[i]
        w_then = np.float64(old[i, 0])
        if not w_then > 0:
            out[i] = 1.0
            continue
        w_now = w_sum[cell]
        growth = (w_now - w_then) / w_now if w_now > 0 else 1.0
        w_safe = w_now if w_now > 0 else 1.0
        shift2 = 0.0
        for a in range(3):
            d = s1[cell, a] / w_safe - np.float64(old[i, 1 + a]) / w_then
            shift2 += d * d
        spread_now = (np.float64(m2[cell, 0]) + m2[cell, 3] + m2[cell, 5]) / w_safe
        spread_then = (np.float64(old[i, 4]) + old[i, 7] + old[i, 9]) / w_then
        noise_now = (np.float64(omega[cell, 0]) + omega[cell, 3] + omega[cell, 5]) / w_safe
        noise_then = (np.float64(old[i, 10]) + old[i, 13] + old[i, 15]) / w_then
        out[i] = max(
            growth, np.sqrt(shift2) / sigma, abs(spread_now - spread_then) / s2, abs(noise_now - noise_then) / s2
        )
    return out
