"""The coarse lower bound of :mod:`geonav.core.astar` (numba): block minima and a Dijkstra over blocks.

See :mod:`geonav.core.astar` for why ``H`` is a lower bound of the cost-to-go. Everything here works on
blocks of ``k x k`` pixels, so it costs a fraction ``1/k²`` of the search.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from geonav.core.prefetch import prefetch

__all__ = ["prepare_grid", "coarse_bound"]


def prepare_grid(cost: np.ndarray, P: int, k: int, *, padded: np.ndarray | None = None):
    """One pass: the cost padded by ``P`` impassable cells (non-finite -> inf), per-block minima of
    ``k x k`` blocks, smallest and largest finite cost, number of finite cells.

    The padded grid is allocated by numpy (which asks the kernel for transparent huge pages; numba's
    allocator does not), then filled by numba; or it is ``padded`` itself, whose interior ``cost`` is
    (non-finite cells set to inf in place)."""
    H, W = cost.shape
    if padded is None:
        padded = np.full((H + 2 * P, W + 2 * P), np.inf, dtype=np.float32)
    bmin, lo, hi, n = _fill(cost, P, k, padded)
    return padded, bmin, lo, hi, n


@nb.njit(cache=True)
def _fill(cost, P, k, padded):
    H, W = cost.shape
    hb, wb = (H + k - 1) // k, (W + k - 1) // k
    bmin = np.full((hb, wb), np.inf, dtype=np.float32)
    lo = np.inf
    hi = -np.inf
    n = 0
    for r in range(H):
        br = r // k
        for c in range(W):
            v = cost[r, c]
            if v < np.inf and v > -np.inf:
                padded[r + P, c + P] = v
                n += 1
                if v < lo:
                    lo = v
                if v > hi:
                    hi = v
                bc = c // k
                if v < bmin[br, bc]:
                    bmin[br, bc] = v
            else:  # NaN / -inf: impassable (a no-op unless ``padded`` is ``cost``'s own buffer)
                padded[r + P, c + P] = np.inf
    return bmin, lo, hi, n


def coarse_bound(bmin: np.ndarray, goal: tuple[int, int], k: int, d_lo: float, c_lo: float, *, ring: int,
                 open_sides: tuple[bool, bool, bool, bool]) -> np.ndarray:
    """Per-block lower bound ``H`` of the cost to the goal (padded by one block on every side).

    Every array here is one pass of numba over the blocks, in float32 where exact (block minima are
    float32 costs), so that a 16-Mpx grid's bound touches about 100 MB of fresh memory, not 260 MB."""
    top, bottom, left, right = open_sides
    c32 = np.float32(c_lo)
    if float(c32) > c_lo:  # the outside floor rounded down: stays a lower bound
        c32 = np.nextafter(c32, np.float32(0))
    # one ring of virtual blocks beyond open sides, at the outside cost floor; then the
    # (2 ring + 1)² minimum filter, inf where the block itself is impassable
    w = _dilated(bmin, c32, bool(top), bool(bottom), bool(left), bool(right), int(ring))
    gb = (goal[0] // k + 1, goal[1] // k + 1)
    # a segment whose next start lies in a diagonal block moved >= 1 pixel along its minor axis too:
    # at least oct(k, 1) = k + sqrt(2) - 1 (8-connected) or |(k, 1)| (knight moves) pixel steps
    diag = (k + math.sqrt(2) - 1) / k if ring == 1 else math.hypot(k, 1) / k
    return _block_dijkstra(w, float(k * d_lo), gb[0], gb[1], diag)


@nb.njit(cache=True)
def _dilated(bmin, c_out, top, bottom, left, right, ring):
    """Block minima with the virtual outside ring, minimum-filtered over (2 ring + 1)² blocks (inf
    outside the array), inf where the block's own minimum is inf (float32, (hb + 2, wb + 2))."""
    hb, wb = bmin.shape
    H, W = hb + 2, wb + 2
    m = np.full((H, W), np.inf, dtype=np.float32)
    m[1:-1, 1:-1] = bmin
    if top:
        m[0, :] = c_out
    if bottom:
        m[-1, :] = c_out
    if left:
        m[:, 0] = c_out
    if right:
        m[:, -1] = c_out
    t = np.empty((H, W), dtype=np.float32)
    for i in range(H):  # along rows
        for j in range(W):
            v = np.float32(np.inf)
            for jj in range(max(j - ring, 0), min(j + ring + 1, W)):
                if m[i, jj] < v:
                    v = m[i, jj]
            t[i, j] = v
    out = np.empty((H, W), dtype=np.float32)
    for i in range(H):  # along columns
        lo, hi = max(i - ring, 0), min(i + ring + 1, H)
        for j in range(W):
            if not (m[i, j] < np.inf):
                out[i, j] = np.inf
                continue
            v = t[lo, j]
            for ii in range(lo + 1, hi):
                if t[ii, j] < v:
                    v = t[ii, j]
            out[i, j] = v
    return out


def _block_dijkstra(w: np.ndarray, scale: float, gr: int, gc: int, diag: float = 1.0) -> np.ndarray:
    """Dijkstra over blocks from the 3x3 blocks around ``(gr, gc)``; a walk's step out of block ``A``
    costs ``w[A] × scale`` (``× diag`` for a diagonal step); float32 distances rounded down by 1e-6.

    A bucket queue of width = the smallest weight settles each bucket in any order (Dial/Dinitz), so
    it is exact without re-openings.
    """
    hb, wb = w.shape
    lo, hi = _finite_range(w)
    wmin = lo * scale if hi >= lo else 1.0
    wmax = hi * scale * diag if hi >= lo else 1.0
    ring = 1 << max(4, int(math.ceil(math.log2(wmax / wmin + 4))))
    width = wmin
    if ring > (1 << 22):
        ring = 1 << 22
        width = wmax / (ring - 4)
    cap = max(1 << 14, 64 * (hb + wb))
    while True:
        dist = np.full(hb * wb, np.inf)
        ok = block_search(w.ravel(), scale, hb, wb, gr, gc, width, ring, dist, cap, diag, NO_PARENTS, NO_SEEDS)
        if ok:
            return _rounded_down(dist).reshape(hb, wb)
        cap *= 4


@nb.njit(cache=True)
def _finite_range(w):
    lo, hi = np.inf, -np.inf
    for v in w.ravel():
        if v < np.inf:
            if v < lo:
                lo = v
            if v > hi:
                hi = v
    return float(lo), float(hi)


@nb.njit(cache=True)
def _rounded_down(dist):
    out = np.empty(dist.shape[0], dtype=np.float32)
    for i in range(dist.shape[0]):  # float32, rounded down: stays a lower bound
        out[i] = np.float32(dist[i] * (1.0 - 1e-6))
    return out


#: ``block_search``'s ``par`` / ``seeds`` when it keeps no block tree and starts afresh
NO_PARENTS = np.zeros(0, dtype=np.uint8)
NO_SEEDS = np.zeros(0, dtype=np.int64)


def ring_for(w: np.ndarray, scale: float, diag: float, width: float) -> int:
    """The bucket ring of :func:`block_search` for weights ``w`` and bucket ``width`` (no cap)."""
    _, hi = _finite_range(w)
    need = max(hi, 0.0) * scale * diag / width + 4
    ring = 16
    while ring < need:
        ring *= 2
    return ring


@nb.njit(cache=True, error_model="numpy")
def block_search(w, scale, hb, wb, gr, gc, width, ring, dist, cap, diag, par, seeds):
    """Dijkstra over ``hb x wb`` blocks from the 3 x 3 blocks around ``(gr, gc)`` (the goal's), in a ring
    of ``ring`` buckets of ``width``; a step out of block ``A`` costs ``w[A] × scale`` (``× diag``
    diagonally). Fills ``dist``; returns False when the entry pool (``cap``) ran out (call again with a
    larger one).

    ``par``: an array of ``hb × wb`` to record each block's parent, the neighbour its distance came from
    (code ``(a + 1) * 3 + (b + 1)``; 255: a source), or :data:`NO_PARENTS`. ``seeds`` (blocks reset by
    :mod:`geonav.core.repair` after weights rose; with ``par``): continue instead of starting afresh —
    each seed is offered its best valid neighbour, then the search runs as usual (costs only rose, so
    no valid block can improve). :data:`NO_SEEDS`: a fresh search. One kernel for the coarse bound
    (:func:`coarse_bound`) and its repairable form (``repair._Bound``).
    """
    mask = ring - 1
    n = hb * wb
    track = par.shape[0] > 0
    head = np.full(ring, -1, dtype=np.int32)
    p_node = np.empty(cap, dtype=np.int32)
    p_next = np.empty(cap, dtype=np.int32)
    free = -1
    used = 0
    count = 0
    inv_w = 1.0 / width
    cur = 0
    if seeds.shape[0] == 0:
        for a in range(-1, 2):
            for b in range(-1, 2):
                r, c = gr + a, gc + b
                if 0 <= r < hb and 0 <= c < wb:
                    v = r * wb + c
                    dist[v] = 0.0
                    if track:
                        par[v] = 255
                    p_node[used] = v
                    p_next[used] = head[0]
                    head[0] = used
                    used += 1
                    count += 1
    else:
        cur = 1 << 62
        for i in range(seeds.shape[0]):
            v = seeds[i]
            vr = v // wb
            vc = v - vr * wb
            if abs(vr - gr) <= 1 and abs(vc - gc) <= 1:  # a source
                dist[v] = 0.0
                par[v] = 255
            else:
                wv = np.float64(w[v]) * scale
                if not (wv < np.inf):
                    continue
                best = np.inf
                bp = 255
                for a in range(-1, 2):
                    r = vr + a
                    if r < 0 or r >= hb:
                        continue
                    for b in range(-1, 2):
                        c = vc + b
                        if (a == 0 and b == 0) or c < 0 or c >= wb:
                            continue
                        du = dist[r * wb + c]
                        nd = du + (wv if a == 0 or b == 0 else wv * diag)
                        if nd < best:
                            best = nd
                            bp = (a + 1) * 3 + (b + 1)
                if not (best < np.inf):
                    continue
                dist[v] = best
                par[v] = bp
            if used == cap:
                return False
            bk = int(dist[v] * inv_w)
            if bk < cur:
                cur = bk
            p_node[used] = v
            p_next[used] = -1
            used += 1
            count += 1
        if count == 0:
            return True
        for e in range(used):  # link them into the ring from ``cur``
            v = p_node[e]
            bk = int(dist[v] * inv_w)
            if bk - cur >= ring:
                bk = cur + ring - 1
            p_next[e] = head[bk & mask]
            head[bk & mask] = e
    while count > 0:
        slot = cur & mask
        while head[slot] != -1:
            e = head[slot]
            nx = p_next[e]
            head[slot] = nx
            if nx != -1:  # fetched while this block is settled (memory-bound): the next block's rows and
                # the queue entry after it
                nx2 = p_next[nx]
                if nx2 != -1:
                    prefetch(p_next, nx2)
                    prefetch(p_node, nx2)
                x = np.int64(p_node[nx])
                for a in range(-1, 2):
                    y = x + a * wb
                    if 0 <= y < n:
                        prefetch(dist, y)
                        prefetch(w, y)
            u = p_node[e]
            p_next[e] = free
            free = e
            count -= 1
            du = dist[u]
            bu = int(du * inv_w)
            if bu < cur:  # stale: settled in an earlier bucket
                continue
            if bu > cur:  # parked beyond the ring: move it on
                bk = bu if bu - cur < ring else cur + ring - 1
                e2 = free
                free = p_next[e2]
                p_node[e2] = u
                p_next[e2] = head[bk & mask]
                head[bk & mask] = e2
                count += 1
                continue
            ur = u // wb
            uc = u - ur * wb
            for a in range(-1, 2):
                r = ur + a
                if r < 0 or r >= hb:
                    continue
                for b in range(-1, 2):
                    c = uc + b
                    if (a == 0 and b == 0) or c < 0 or c >= wb:
                        continue
                    v = r * wb + c
                    wv = np.float64(w[v]) * scale
                    nd = du + (wv if a == 0 or b == 0 else wv * diag)
                    if nd < dist[v]:
                        dist[v] = nd
                        if track:
                            par[v] = (1 - a) * 3 + (1 - b)  # v's parent is u: the step from v back to u
                        bk = int(nd * inv_w)
                        if bk - cur >= ring:
                            bk = cur + ring - 1
                        if free != -1:
                            e2 = free
                            free = p_next[e2]
                        else:
                            if used == cap:
                                return False
                            e2 = used
                            used += 1
                        p_node[e2] = v
                        p_next[e2] = head[bk & mask]
                        head[bk & mask] = e2
                        count += 1
        cur += 1
    return True
