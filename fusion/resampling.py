"""Adaptive re-sampling guided by the confidence of the local fits: Pauly, Mitra & Guibas 2004, Sec. 6.1, Fig. 8.

Points are removed where the confidence is high and inserted where it is low. The error of a sample is its
surface variation lambda_i = lambda_min / tr C_i (Sec. 3.2; 0 = perfect linear fit, confidence 1 - d lambda_i),
the per-point term of the confidence map C_P (Eq. 6). Because sigma_i = scale * eta_i follows the local spacing
(Eq. 11), inserting points shrinks the kernels there until they no longer see a second sheet of the surface
or bend round a curve, so the result is curvature adaptive and dense where two sheets come close.

After every batch of insertions or removals the fits are updated incrementally (:class:`IncrementalFits`):
only the samples whose k-neighbour spacing eta_i or whose kernel support (``cutoff * sigma_i``) contains an
inserted or removed point are refitted (Eqs. 3, 11); every other C_i, lambda_i and normal is kept as it was,
and so are their terms of F_P and C_P (Eqs. 5, 6). The KD-tree is rebuilt per batch (O(N log N) in C, a few
milliseconds for 10^5 points); the refit, the expensive part, is proportional to the batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fusion._linalg import smallest_eigenpairs
from fusion._validation import as_points, as_positive_float, as_positive_int
from fusion.local_fits import DEFAULT_CUTOFF, LocalFits, PointRows, _accumulate_chunk, _expected_support

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
Projector = Callable[[FloatArray], FloatArray]

# An edge p_i -> p_j is "along the surface" when it makes at most 30 degrees with the tangent plane of p_i.
_TANGENT_SINE = 0.5
# Candidate edges per sample for insertion: the nearest neighbours, enough to find one on each side.
_EDGE_NEIGHBOURS = {2: 6, 3: 12}
# Normals are trusted for the Hermite midpoint where both fits have confidence 1 - d lambda >= 0.5.
_RELIABLE = 0.5


@dataclass(frozen=True)
class ResamplingStep:
    """One batch: points removed and inserted, samples refitted, the count after it and its largest lambda."""

    removed: int
    inserted: int
    refitted: int
    count: int
    max_variation: float


@dataclass(frozen=True, eq=False)
class ResamplingResult:
    """The re-sampled points (M, d), their fits (maintained incrementally) and one record per batch."""

    points: FloatArray
    fits: LocalFits
    steps: tuple[ResamplingStep, ...]

    @property
    def refitted(self) -> int:
        """Samples refitted over all batches (compare with ``len(steps) * count`` for refitting from scratch)."""
        return sum(s.refitted for s in self.steps)


class IncrementalFits(PointRows):
    """Local fits (Eqs. 3, 11, Sec. 3.2) of a changing point set, refitted only where a batch changed them.

    ``apply(remove=..., insert=...)`` removes rows and appends points, then recomputes eta_i, sigma_i, C_i,
    lambda_i and the normal of exactly the samples whose fit can have changed:

    - eta_i depends on the distance r_i to the k-th nearest other sample, so it changes only when an inserted or
      removed point lies within r_i of p_i;
    - C_i = sum_j phi_i(|p_i - p_j|) p_ij p_ij^T depends only on sigma_i and on the samples within
      ``cutoff * sigma_i``, so it changes only when sigma_i changed or a changed point lies within
      ``cutoff * max(old sigma_i, new sigma_i)``.

    The result equals :func:`fusion.analyze` of the current points (up to rounding; the tests check it).
    Noise covariances are not supported: inserted points have no measured noise.
    """

    def __init__(self, points: ArrayLike, *, scale: float = 1.0, k: int = 8, cutoff: float = DEFAULT_CUTOFF) -> None:
        self.k = as_positive_int(k, name="k")
        self.scale = as_positive_float(scale, name="scale")
        self.cutoff = as_positive_float(cutoff, name="cutoff")
        pts = as_points(points, min_count=self.k + 1)
        n, d = pts.shape
        m = d - 1
        self._spacing_factor = (math.pi ** (m / 2) / math.gamma(m / 2 + 1) / self.k) ** (1.0 / m)
        self.points = pts.copy()
        self._kth = np.zeros(n)
        self.sigma = np.zeros(n)
        self.C = np.zeros((n, d, d))
        self.variation = np.zeros(n)
        self.normals = np.zeros((n, d))
        self.degenerate = np.zeros(n, dtype=bool)
        self.tree = cKDTree(self.points)
        self._refit_spacing(np.arange(n))
        self._refit_covariance(np.arange(n))

    @property
    def spacing(self) -> FloatArray:
        """eta_i (N,), as :func:`fusion.estimate_spacing` computes it."""
        out: FloatArray = self._spacing_factor * self._kth
        return out

    def fits(self) -> LocalFits:
        """A snapshot of the current fits (copies), for :func:`fusion.likelihood_map` and the other maps."""
        d = self.dim
        return LocalFits(
            points=self.points.copy(),
            spacing=self.spacing,
            sigma=self.sigma.copy(),
            C=self.C.copy(),
            variation=self.variation.copy(),
            normals=self.normals.copy(),
            confidence=1.0 - d * self.variation,
            degenerate=self.degenerate.copy(),
            covariances=None,
            scale=self.scale,
            k=self.k,
            cutoff=self.cutoff,
        )

    def apply(self, *, remove: ArrayLike | None = None, insert: ArrayLike | None = None) -> int:
        """Remove the rows ``remove`` (indices into the current points) and append ``insert`` (M, d).

        Kept rows keep their order; inserted points follow them. Returns the number of samples refitted
        (inserted points included). Raises ValueError on bad indices or points, or if fewer than k + 1 points
        would remain.
        """
        d = self.dim
        rows = np.zeros(0, dtype=np.intp) if remove is None else np.unique(np.asarray(remove, dtype=np.intp))
        if rows.size and (rows[0] < 0 or rows[-1] >= self.count):
            raise ValueError(f"remove holds indices outside 0..{self.count - 1}")
        added = np.zeros((0, d)) if insert is None else as_points(insert, name="insert", min_count=0)
        if added.shape[1] != d:
            raise ValueError(f"insert must have shape (M, {d}), got {added.shape}")
        if self.count - len(rows) + len(added) < self.k + 1:
            raise ValueError(f"at least k + 1 = {self.k + 1} points must remain")
        if not len(rows) and not len(added):
            return 0
        changed = np.concatenate([self.points[rows], added])
        keep = np.ones(self.count, dtype=bool)
        keep[rows] = False
        old_sigma = self.sigma[keep]
        old_kth = self._kth[keep]
        n_kept = int(keep.sum())
        self.points = np.concatenate([self.points[keep], added])
        self._kth = np.concatenate([old_kth, np.zeros(len(added))])
        self.sigma = np.concatenate([old_sigma, np.zeros(len(added))])
        self.C = np.concatenate([self.C[keep], np.zeros((len(added), d, d))])
        self.variation = np.concatenate([self.variation[keep], np.zeros(len(added))])
        self.normals = np.concatenate([self.normals[keep], np.zeros((len(added), d))])
        self.degenerate = np.concatenate([self.degenerate[keep], np.zeros(len(added), dtype=bool)])
        self.tree = cKDTree(self.points)
        new_rows = np.arange(n_kept, self.count)
        # Distance from every kept sample to the nearest changed point: one query against the (small) batch.
        near, _ = cKDTree(changed).query(self.points[:n_kept], k=1, workers=-1)
        spacing_rows = np.concatenate([np.flatnonzero(near <= old_kth * (1 + 1e-12)), new_rows])
        self._refit_spacing(spacing_rows)
        reach = self.cutoff * np.maximum(old_sigma, self.sigma[:n_kept]) * (1 + 1e-12)
        refit = np.union1d(np.flatnonzero(near <= reach), spacing_rows)
        self._refit_covariance(refit)
        return len(refit)

    def _refit_spacing(self, rows: IntArray) -> None:
        if not len(rows):
            return
        dist, _ = self.tree.query(self.points[rows], k=self.k + 1, workers=-1)
        self._kth[rows] = dist[:, self.k]
        self.sigma[rows] = self.scale * self._spacing_factor * self._kth[rows]

    def _refit_covariance(self, rows: IntArray) -> None:
        if not len(rows):
            return
        n, d = self.points.shape
        first_k = min(n, max(self.k + 1, 2 * _expected_support(d, self.scale, self.cutoff)))
        radius = self.cutoff * self.sigma
        order = rows[np.argsort(radius[rows], kind="stable")]
        _accumulate_chunk(self.points, self.tree, order, self.sigma, radius, None, None, first_k, out=self.C)
        lam_min, normals, trace, degenerate = smallest_eigenpairs(self.C[rows])
        with np.errstate(invalid="ignore", divide="ignore"):
            variation = np.where(trace > 0, lam_min / trace, 1.0 / d)
        self.variation[rows] = np.clip(variation, 0.0, 1.0 / d)
        self.normals[rows] = normals
        self.degenerate[rows] = degenerate


def downsample(
    points: ArrayLike,
    *,
    target: int | None = None,
    max_variation: float | None = None,
    scale: float = 1.0,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    batch: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> ResamplingResult:
    """Remove samples where the confidence is high (small lambda_i) until ``target`` points remain or no sample
    can go without pushing a surface variation above ``max_variation`` (Sec. 6.1).

    Each batch removes the most confident samples, at most one per kernel support (no two removed samples
    within ``cutoff * sigma`` of each other), then updates the fits incrementally. With ``max_variation``, a
    removal after which a refitted sample has lambda > ``max_variation`` (and more than before) is undone and
    that sample kept for good, so the result never exceeds the bound where the input did not.

    Parameters
    ----------
    points : (N, d) array_like, d in {2, 3}.
    target : points to keep, k + 1 <= target <= N; and/or
    max_variation : the error bound on lambda_i, in (0, 1/d].
    scale, k, cutoff : the fits (Eq. 11: sigma_i = scale * eta_i from k neighbours; support ``cutoff * sigma_i``).
    batch : removals per batch (default: 1% of N, at least 1).
    progress : called with the fraction done in [0, 1].

    Returns
    -------
    ResamplingResult; its points are a subset of the input, in input order.
    """
    state, target, bound, per_batch = _setup(points, target, max_variation, scale, k, cutoff, batch)
    start = state.count
    if target is not None and target > start:
        raise ValueError(f"target {target} is above the {start} points given: use upsample to add points")
    goal = target if target is not None else state.k + 1
    locked = np.zeros(state.count, dtype=bool)
    steps: list[ResamplingStep] = []
    while state.count > goal:
        candidates = np.flatnonzero(~locked)
        if bound is not None:
            candidates = candidates[state.variation[candidates] < bound]
        if not len(candidates):
            break
        ordered = candidates[np.argsort(state.variation[candidates], kind="stable")]
        chosen = _independent(state, ordered[: 8 * per_batch])[: min(per_batch, state.count - goal)]
        before = state.variation.copy()
        removed_points = state.points[chosen]
        keep = np.ones(state.count, dtype=bool)
        keep[chosen] = False
        old_index = np.flatnonzero(keep)
        refitted = state.apply(remove=chosen)
        locked = locked[keep]
        undone = 0
        if bound is not None:
            worse = (state.variation > bound) & (state.variation > before[old_index] + 1e-12)
            if worse.any():
                # Put back every removed sample whose removal can have changed a sample that got worse.
                reach = state.cutoff * state.sigma[worse].max() + state._kth[worse].max()
                near = cKDTree(state.points[worse]).query(removed_points, k=1, distance_upper_bound=reach)[0]
                back = removed_points[np.isfinite(near)]
                undone = len(back)
                refitted += state.apply(insert=back)
                locked = np.concatenate([locked, np.ones(undone, dtype=bool)])
        steps.append(_step(state, removed=len(chosen) - undone, inserted=0, refitted=refitted))
        if progress is not None:
            progress(min(1.0, (start - state.count) / max(start - goal, 1)))
    return _result(state, steps, progress)


def upsample(
    points: ArrayLike,
    *,
    target: int | None = None,
    max_variation: float | None = None,
    project: Projector | None = None,
    min_spacing: float | None = None,
    scale: float = 1.0,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    batch: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> ResamplingResult:
    """Insert points where the confidence is low (large lambda_i) until there are ``target`` points or every
    lambda_i is at most ``max_variation`` (Sec. 6.1, Fig. 8).

    Each batch takes the least confident samples (largest lambda_i) and, for each, the longest edge p_a p_b in
    its k-neighbourhood (which sets sigma_i, Eq. 11) that runs along the tangent planes of p_a and p_b (within
    30 degrees) and is a Gabriel edge (no sample nearer to its midpoint than p_a and p_b). The new point is the
    midpoint projected onto the local fits: the cubic Hermite curve through p_a, p_b with the fitted normals
    n_a, n_b, i.e. the midpoint moved by (L / 8) ((n_b - n_a) . e) along the mean normal (e the unit edge, L its
    length; exact to second order on a smooth curve with exact normals; the plain midpoint where the normals
    disagree or a fit has confidence 1 - d lambda < 0.5).
    With ``project``, the midpoints go wherever that function sends them instead, e.g. to the closest point of
    a known surface (the paper's Fig. 8 up-samples "a given continuous surface").

    Parameters
    ----------
    points : (N, d) array_like, d in {2, 3}.
    target : points to reach (>= N); and/or
    max_variation : insert until no lambda_i exceeds this, in (0, 1/d].
    project : optional map (M, d) -> (M, d) applied to the new points.
    min_spacing : no edge shorter than 2 * min_spacing is split (default: a quarter of the smallest initial
        eta_i), which ends the insertion where noise keeps lambda_i high.
    scale, k, cutoff, batch, progress : as in :func:`downsample` (batch default: 5% of N, at least 1).
    """
    state, target, bound, per_batch = _setup(points, target, max_variation, scale, k, cutoff, batch, share=0.05)
    start = state.count
    if target is not None and target < start:
        raise ValueError(f"target {target} is below the {start} points given: use downsample to remove points")
    spacing = 0.25 * float(state.spacing.min()) if min_spacing is None else min_spacing
    shortest = 2.0 * as_positive_float(spacing, name="min_spacing")
    steps: list[ResamplingStep] = []
    exhausted = np.zeros(state.count, dtype=bool)
    over_at_start, done = 0, 0.0
    while target is None or state.count < target:
        order = np.argsort(-state.variation, kind="stable")
        order = order[~exhausted[order]]
        if bound is not None:
            order = order[state.variation[order] > bound]
        if target is None and progress is not None:  # done: the share of the samples over the bound at the start
            over_at_start = over_at_start or len(order)  # that no longer are (or have no edge left to split)
            done = max(done, 1.0 - len(order) / max(over_at_start, 1))
            progress(done)
        if not len(order):
            break
        want = per_batch if target is None else min(per_batch, target - state.count)
        new, barren = _insertion_points(state, order, want, shortest)
        # More samples only shorten edges and block midpoints, so a sample without an edge to split stays so.
        exhausted[barren] = True
        if not len(new):
            continue
        if project is not None:
            new = _projected(project, new)
        refitted = state.apply(insert=new)
        exhausted = np.concatenate([exhausted, np.zeros(len(new), dtype=bool)])
        steps.append(_step(state, removed=0, inserted=len(new), refitted=refitted))
        if progress is not None and target is not None:
            progress(min(1.0, (state.count - start) / max(target - start, 1)))
    return _result(state, steps, progress)


def _setup(
    points: ArrayLike,
    target: int | None,
    max_variation: float | None,
    scale: float,
    k: int,
    cutoff: float,
    batch: int | None,
    *,
    share: float = 0.01,
) -> tuple[IncrementalFits, int | None, float | None, int]:
    if target is None and max_variation is None:
        raise ValueError("give a target count, an error bound max_variation, or both")
    state = IncrementalFits(points, scale=scale, k=k, cutoff=cutoff)
    if state.dim not in (2, 3):
        raise ValueError(f"re-sampling works on 2D or 3D points, got dimension {state.dim}")
    if target is not None:
        target = as_positive_int(target, name="target")
        if target < state.k + 1:
            raise ValueError(f"target must be at least k + 1 = {state.k + 1}, got {target}")
    bound = None
    if max_variation is not None:
        bound = as_positive_float(max_variation, name="max_variation")
        if bound > 1.0 / state.dim:
            raise ValueError(f"max_variation must be at most 1/d = {1.0 / state.dim:.4g}, got {bound}")
    per_batch = max(1, int(share * state.count)) if batch is None else as_positive_int(batch, name="batch")
    return state, target, bound, per_batch


def _independent(state: IncrementalFits, ordered: IntArray) -> IntArray:
    """Greedy subset of ``ordered`` (best first) with no two samples within each other's kernel support."""
    radius = state.cutoff * state.sigma
    taken = np.zeros(state.count, dtype=bool)
    blocked = np.zeros(state.count, dtype=bool)
    neighbours = state.tree.query_ball_point(state.points[ordered], radius[ordered])
    for i, near in zip(ordered, neighbours, strict=True):
        if blocked[i]:
            continue
        taken[i] = True
        blocked[near] = True
    chosen = ordered[taken[ordered]]
    return chosen


def _insertion_points(
    state: IncrementalFits, order: IntArray, want: int, shortest: float
) -> tuple[FloatArray, IntArray]:
    """Up to ``want`` new points for the samples ``order`` (worst first), and the samples examined that have no
    edge to split: (points (M, d), rows).

    A sample's kernel width follows the distance to its k-th neighbour (Eq. 11), so the edge split for it is the
    longest splittable edge of any sample in its k-neighbourhood (itself included); an edge is splittable when it
    runs along the tangent plane, is a Gabriel edge and is at least ``shortest`` long.
    """
    d = state.dim
    tried = order[: max(4 * want, 16)]
    _, members = state.tree.query(state.points[tried], k=min(state.count, state.k + 1), workers=-1)
    unique, slot = np.unique(members, return_inverse=True)
    length, partner = _longest_edges(state, unique, shortest)
    per_member = length[slot.reshape(members.shape)]
    pick = np.argmax(per_member, axis=1)
    rows = np.arange(len(tried))
    usable = per_member[rows, pick] > 0
    seen: set[tuple[int, int]] = set()
    accepted: list[FloatArray] = []
    for t in np.flatnonzero(usable):
        u = slot.reshape(members.shape)[t, pick[t]]
        i, j = int(unique[u]), int(partner[u])
        if (min(i, j), max(i, j)) in seen:
            continue
        if max(state.variation[i], state.variation[j]) * d <= _RELIABLE:
            point = _hermite_midpoint(state.points[i], state.points[j], state.normals[i], state.normals[j])
        else:
            point = 0.5 * (state.points[i] + state.points[j])
        # Two samples may pick edges whose midpoints nearly coincide (e.g. across a corner): keep one.
        if accepted and np.min(np.linalg.norm(np.asarray(accepted) - point, axis=1)) < 0.45 * length[u]:
            continue
        seen.add((min(i, j), max(i, j)))
        accepted.append(point)
        if len(accepted) >= want:
            break
    return np.asarray(accepted).reshape(-1, d), tried[~usable]


def _longest_edges(state: IncrementalFits, rows: IntArray, shortest: float) -> tuple[FloatArray, IntArray]:
    """For each sample of ``rows``: the length of its longest splittable edge (-1 if none) and its other end."""
    d = state.dim
    kq = min(state.count, _EDGE_NEIGHBOURS[d] + 1)
    dist, nbr = state.tree.query(state.points[rows], k=kq, workers=-1)
    dist, nbr = dist[:, 1:], nbr[:, 1:]
    edge = state.points[nbr] - state.points[rows][:, None, :]
    unit = edge / np.maximum(dist, np.finfo(np.float64).tiny)[..., None]
    # Along the tangent planes of both ends: a fit that sees two sheets may have a normal along the surface.
    along = np.abs(np.einsum("tka,ta->tk", unit, state.normals[rows])) <= _TANGENT_SINE
    along &= np.abs(np.einsum("tka,tka->tk", unit, state.normals[nbr])) <= _TANGENT_SINE
    mid = state.points[rows][:, None, :] + 0.5 * edge
    clearance, _ = state.tree.query(mid.reshape(-1, d), k=1, workers=-1)
    gabriel = clearance.reshape(dist.shape) >= 0.5 * dist * (1 - 1e-9)
    score = np.where(along & gabriel & (dist >= shortest), dist, -1.0)
    best = np.argmax(score, axis=1)
    picked = np.arange(len(rows))
    return score[picked, best], nbr[picked, best]


def _hermite_midpoint(a: FloatArray, b: FloatArray, na: FloatArray, nb: FloatArray) -> FloatArray:
    """Midpoint of the cubic Hermite curve a -> b whose normals are na, nb (either orientation)."""
    edge = b - a
    length = float(np.linalg.norm(edge))
    mid: FloatArray = 0.5 * (a + b)
    if length == 0:
        return mid
    e = edge / length
    nb = nb if float(np.dot(na, nb)) >= 0 else -nb
    if float(np.dot(na, nb)) < 0.7 or abs(float(np.dot(na, e))) > _TANGENT_SINE or abs(float(np.dot(nb, e))) > 0.5:
        return mid
    mean = na + nb
    mean /= np.linalg.norm(mean)
    out: FloatArray = mid + 0.125 * length * float(np.dot(nb - na, e)) * mean
    return out


def _projected(project: Projector, new: FloatArray) -> FloatArray:
    moved = np.asarray(project(new.copy()), dtype=np.float64)
    if moved.shape != new.shape or not np.isfinite(moved).all():
        raise ValueError(f"project must return finite points of shape {new.shape}, got {moved.shape}")
    return moved


def _step(state: IncrementalFits, *, removed: int, inserted: int, refitted: int) -> ResamplingStep:
    return ResamplingStep(
        removed=removed,
        inserted=inserted,
        refitted=refitted,
        count=state.count,
        max_variation=float(state.variation.max()),
    )


def _result(
    state: IncrementalFits, steps: list[ResamplingStep], progress: Callable[[float], None] | None
) -> ResamplingResult:
    if progress is not None:
        progress(1.0)
    return ResamplingResult(points=state.points.copy(), fits=state.fits(), steps=tuple(steps))
