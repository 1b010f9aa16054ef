"""Compiled kernels of the fused cloud: a voxel hash with per-cell weighted moments.

Cells are keyed by their integer voxel coordinates packed into one int64 (21 bits per axis, offset so
that they are non-negative). Two levels, as in voxblox: a hash
table (linear probing, at most half full) maps a 4x4x4 block to its index, and ``block_cells[index]``
holds the slots of its 64 cells (-1 = no cell). The cells within a few rings of a cell lie in the 3x3x3
blocks around its own (for up to 4 rings): a refresh gathers them once per block, for all of its cells.
All functions are pure over the arrays they are given.
"""

from __future__ import annotations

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


@njit(cache=True)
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


@njit(cache=True)
def lookup(
    table_keys: NDArray[np.int64], table_blocks: NDArray[np.int32], block_cells: NDArray[np.int32], key: np.int64
) -> int:
    """Slot of the cell ``key``, or -1."""
    block, local = _split(key)
    index = find_block(table_keys, table_blocks, block)
    if index < 0:
        return -1
    return int(block_cells[index, local])


@njit(cache=True)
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


@njit(cache=True)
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
    m2: NDArray[np.float64],
    omega: NDArray[np.float32],
    n_touched: int,
    normals: NDArray[np.float32],
    viewpoint: NDArray[np.float64],
    queued: NDArray[np.int32],
    epoch: int,
    pending: NDArray[np.int32],
    n_pending: int,
) -> tuple[int, int, int, int, int]:
    """Add weighted observations points[start:] to their cells, inserting new cells and blocks.

    Returns (next point, n_blocks, n_cells, n_touched, n_pending); it stops early when the cell or block
    arrays are full (the caller grows them and calls again) and never lets the block table pass half full.
    covariances are (N, 3, 3); a cell keeps their unique entries xx xy xz yy yz zz, weighted, and the weighted
    second moment of its observations about the cell's centre, sum w (p - c)(p - c)^T (``m2``, same order):
    about the centre, not the origin, so that the scatter inside a cell keeps its digits far from the origin.
    last_frame marks the cells seen in this frame (n_touched counts them); a cell not yet queued in this
    refresh epoch is appended to ``pending``. A new cell's normal starts as the direction to the viewpoint,
    which gives the refreshed normal its side.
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
            last_frame[slot] = frame
            n_touched += 1
            if queued[slot] != epoch:
                queued[slot] = epoch
                pending[n_pending] = slot
                n_pending += 1
        w = weights[i]
        count[slot] += 1
        w_sum[slot] += w
        w2_sum[slot] += w * w
        s1[slot, 0] += w * x
        s1[slot, 1] += w * y
        s1[slot, 2] += w * z
        ex, ey, ez = x - (ix + 0.5) * voxel, y - (iy + 0.5) * voxel, z - (iz + 0.5) * voxel
        m2[slot, 0] += w * ex * ex
        m2[slot, 1] += w * ex * ey
        m2[slot, 2] += w * ex * ez
        m2[slot, 3] += w * ey * ey
        m2[slot, 4] += w * ey * ez
        m2[slot, 5] += w * ez * ez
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
def _within(a: int, b: int, c: int, local: int, reach: int) -> bool:
    """Whether cell ``local`` of the block at offset (a, b, c) blocks lies within ``reach`` rings of the block at
    offset 0 (whose cells have in-block coordinates 0..3)."""
    x, y, z = a * 4 + (local >> 4), b * 4 + ((local >> 2) & 3), c * 4 + (local & 3)
    return -reach <= x <= 3 + reach and -reach <= y <= 3 + reach and -reach <= z <= 3 + reach


@njit(cache=True, inline="always")
def _block_coordinates(block: np.int64) -> tuple[np.int64, np.int64, np.int64]:
    """The (offset) block coordinates of a block key (``_split``'s packing)."""
    return block >> 38, (block >> 19) & _BLOCK_BITS, block & _BLOCK_BITS


@njit(cache=True)
def dirty_cells(
    touched_blocks: NDArray[np.int64],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_cells: NDArray[np.int32],
    queued: NDArray[np.int32],
    epoch: int,
    reach: int,
) -> NDArray[np.int32]:
    """Every cell whose statistics a cell of ``touched_blocks`` (unique block keys) enters, each once: the cells
    within ``reach`` rings of a touched block (a superset of those within ``reach`` rings of a touched cell; the
    blocks around are read whole, which costs less than visiting rings cell by cell).

    ``queued`` holds the epoch in which a cell was queued by ``accumulate``; here a listed cell is marked
    -(epoch + 2), which no epoch equals, so the same array serves both.
    """
    mark = -(epoch + 2)
    span = (reach + 3) >> 2
    out = np.empty(max(touched_blocks.shape[0] * 64, 1024), np.int32)
    n = 0
    for t in range(touched_blocks.shape[0]):
        bx, by, bz = _block_coordinates(touched_blocks[t])
        for a in range(-span, span + 1):
            for b in range(-span, span + 1):
                for c in range(-span, span + 1):
                    index = find_block(table_keys, table_blocks, ((bx + a) << 38) | ((by + b) << 19) | (bz + c))
                    if index < 0:
                        continue
                    for local in range(64):
                        slot = block_cells[index, local]
                        if slot < 0 or not _within(a, b, c, local, reach):
                            continue
                        if queued[slot] != mark:
                            queued[slot] = mark
                            if n == out.shape[0]:
                                grown = np.empty(2 * n, np.int32)
                                grown[:n] = out
                                out = grown
                            out[n] = slot
                            n += 1
    return out[:n]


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


_GATHERED = 17  # per gathered cell: mean (3), W, scatter S (6), sum w Omega (6), mean noise trace


@njit(cache=True)
def _gather(
    bx: np.int64,
    by: np.int64,
    bz: np.int64,
    reach: int,
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_cells: NDArray[np.int32],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float64],
    omega: NDArray[np.float32],
    voxel: float,
    out: NDArray[np.float64],
) -> int:
    """Into ``out`` (rows of ``_GATHERED``), every cell within ``reach`` rings of the block (bx, by, bz): its mean,
    weight, scatter about its mean (from the moment about its centre: S = M2 - W e e^T, e = mean - centre), noise
    sum and mean noise trace. Returns the rows written."""
    span = (reach + 3) >> 2
    m = 0
    for a in range(-span, span + 1):
        for b in range(-span, span + 1):
            for c in range(-span, span + 1):
                index = find_block(table_keys, table_blocks, ((bx + a) << 38) | ((by + b) << 19) | (bz + c))
                if index < 0:
                    continue
                for local in range(64):
                    slot = block_cells[index, local]
                    if slot < 0 or not _within(a, b, c, local, reach):
                        continue
                    x, y, z = (bx + a) * 4 + (local >> 4), (by + b) * 4 + ((local >> 2) & 3), (bz + c) * 4 + (local & 3)
                    w = w_sum[slot]
                    mx, my, mz = s1[slot, 0] / w, s1[slot, 1] / w, s1[slot, 2] / w
                    ex = mx - (x - _OFFSET + 0.5) * voxel
                    ey = my - (y - _OFFSET + 0.5) * voxel
                    ez = mz - (z - _OFFSET + 0.5) * voxel
                    row = out[m]
                    row[0], row[1], row[2], row[3] = mx, my, mz, w
                    row[4] = m2[slot, 0] - w * ex * ex
                    row[5] = m2[slot, 1] - w * ex * ey
                    row[6] = m2[slot, 2] - w * ex * ez
                    row[7] = m2[slot, 3] - w * ey * ey
                    row[8] = m2[slot, 4] - w * ey * ez
                    row[9] = m2[slot, 5] - w * ez * ez
                    for k in range(6):
                        row[10 + k] = omega[slot, k]
                    row[16] = (omega[slot, 0] + omega[slot, 3] + omega[slot, 5]) / w
                    m += 1
    return m


@njit(cache=True, parallel=True)
def refresh_cells(
    cells: NDArray[np.int32],
    starts: NDArray[np.int64],
    table_keys: NDArray[np.int64],
    table_blocks: NDArray[np.int32],
    block_cells: NDArray[np.int32],
    cell_keys: NDArray[np.int64],
    w_sum: NDArray[np.float64],
    s1: NDArray[np.float64],
    m2: NDArray[np.float64],
    omega: NDArray[np.float32],
    voxel: float,
    sigma: float,
    cutoff: float,
    reach: int,
    with_noise: bool,
    cov: NDArray[np.float32],
    normals: NDArray[np.float32],
    variation: NDArray[np.float32],
) -> None:
    """Recompute C_i (Eq. 3), or C-bar_i (Eq. 8) when with_noise, and lambda_i (Sec. 3.2) of the given cells,
    sorted by block: the block ``g``'s cells are ``cells[starts[g]:starts[g + 1]]``.

    The moment form of Eq. 3 about the cell's mean mu_i: every cell c whose mean lies within ``cutoff * sigma``
    of mu_i (the cell itself included; ``reach`` rings hold them all) adds
        phi_c (S_c + W_c (mu_c - mu_i)(mu_c - mu_i)^T),   phi_c = exp(-|mu_c - mu_i|^2 / sigma^2)  (Eq. 11),
    where W_c is the cell's weight and S_c = sum_j w_j (p_j - mu_c)(p_j - mu_c)^T the scatter of its
    observations. This is sum_j w_j phi (p_j - mu_i)(p_j - mu_i)^T over the raw observations with phi taken at
    each cell's mean instead of at each observation (the one approximation; see ``fusion.fused_cloud``). With
    noise, phi also holds the noise traces of Eq. 7 (the cells' mean observation noise) and Eq. 8 adds
    phi_c (W_c Omega_i + sum_{j in c} w_j Omega_j), Omega_i the mean observation noise of cell i. The cells
    around a block are gathered once (``_gather``) for all of the block's cells. Normals keep the side of their
    previous value (new cells start facing their first viewpoint). Blocks run in parallel.
    """
    span = (reach + 3) >> 2
    rows = (2 * span + 1) ** 3 * 64
    inv_s2 = 1.0 / (sigma * sigma)
    limit = cutoff * cutoff * sigma * sigma
    groups = starts.shape[0] - 1
    chunk = 16
    for first in prange((groups + chunk - 1) // chunk):
        near = np.empty((rows, _GATHERED))
        for g in range(first * chunk, min(groups, (first + 1) * chunk)):
            key = cell_keys[cells[starts[g]]]
            bx, by, bz = ((key >> 42) & _MASK) >> 2, ((key >> 21) & _MASK) >> 2, (key & _MASK) >> 2
            m = _gather(bx, by, bz, reach, table_keys, table_blocks, block_cells, w_sum, s1, m2, omega, voxel, near)
            for t in range(starts[g], starts[g + 1]):
                slot = cells[t]
                inv_w = 1.0 / w_sum[slot]
                px, py, pz = s1[slot, 0] * inv_w, s1[slot, 1] * inv_w, s1[slot, 2] * inv_w
                tr_i = (omega[slot, 0] + omega[slot, 3] + omega[slot, 5]) * inv_w
                c0 = c1 = c2 = c3 = c4 = c5 = 0.0
                k_sum = 0.0  # sum_c phi_c W_c, for Eq. 8's Omega_i term
                for r in range(m):
                    row = near[r]
                    dx, dy, dz = row[0] - px, row[1] - py, row[2] - pz
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 > limit:
                        continue
                    phi = np.exp(-(d2 + tr_i + row[16]) * inv_s2) if with_noise else np.exp(-d2 * inv_s2)
                    w = row[3]
                    c0 += phi * (row[4] + w * dx * dx)
                    c1 += phi * (row[5] + w * dx * dy)
                    c2 += phi * (row[6] + w * dx * dz)
                    c3 += phi * (row[7] + w * dy * dy)
                    c4 += phi * (row[8] + w * dy * dz)
                    c5 += phi * (row[9] + w * dz * dz)
                    if with_noise:
                        k_sum += phi * w
                        c0 += phi * row[10]
                        c1 += phi * row[11]
                        c2 += phi * row[12]
                        c3 += phi * row[13]
                        c4 += phi * row[14]
                        c5 += phi * row[15]
                if with_noise:
                    f = k_sum * inv_w
                    c0 += f * omega[slot, 0]
                    c1 += f * omega[slot, 1]
                    c2 += f * omega[slot, 2]
                    c3 += f * omega[slot, 3]
                    c4 += f * omega[slot, 4]
                    c5 += f * omega[slot, 5]
                l0, l1, l2, nx, ny, nz = _smallest_eigenpair(c0, c1, c2, c3, c4, c5)
                total = l0 + l1 + l2
                ox, oy, oz = normals[slot, 0], normals[slot, 1], normals[slot, 2]
                if nx * ox + ny * oy + nz * oz < 0:
                    nx, ny, nz = -nx, -ny, -nz
                cov[slot, 0], cov[slot, 1], cov[slot, 2] = c0, c1, c2
                cov[slot, 3], cov[slot, 4], cov[slot, 5] = c3, c4, c5
                normals[slot, 0], normals[slot, 1], normals[slot, 2] = nx, ny, nz
                variation[slot] = min(max(l0, 0.0) / total, 1.0 / 3.0) if total > 0 else 1.0 / 3.0


@njit(cache=True)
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
