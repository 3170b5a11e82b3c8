"""The numba kernels behind ``reloc.core.kernels`` (imported only when numba is installed)."""

from __future__ import annotations

import numba
import numpy as np
from numba.extending import intrinsic

_jit = numba.njit(cache=True, nogil=True)

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_S1, _S2, _S4, _S56 = np.uint64(1), np.uint64(2), np.uint64(4), np.uint64(56)


@_jit
def popcount64(x):  # pragma: no cover - compiled
    x = x - ((x >> _S1) & _M1)
    x = (x & _M2) + ((x >> _S2) & _M2)
    x = (x + (x >> _S4)) & _M4
    return (x * _H01) >> _S56


@_jit
def _best_two_at(px, py, r, pred, m_desc, p, order, left, x0, y0, band_px, tx, ty, t_oct,
                 t_desc):  # pragma: no cover - compiled
    n_bands, width = left.shape
    rr = r * r
    b0 = max(int(np.floor((py - r) / band_px)) - y0, 0)
    b1 = min(int(np.floor((py + r) / band_px)) - y0, n_bands - 1)
    c_lo = min(max(int(np.floor(px - r)) - x0, 0), width - 1)
    c_hi = min(max(int(np.floor(px + r)) - x0 + 1, 0), width - 1)
    bj, bd, sj, sd = -1, 1 << 30, -1, 1 << 30
    for b in range(b0, b1 + 1):
        for s in range(left[b, c_lo], left[b, c_hi]):
            j = order[s]
            dx = px - tx[j]
            dy = py - ty[j]
            if dx * dx + dy * dy > rr or abs(t_oct[j] - pred) > 1:
                continue
            d = 0
            for w in range(t_desc.shape[1]):
                d += int(popcount64(m_desc[p, w] ^ t_desc[j, w]))
            if d < bd:
                sj, sd = bj, bd
                bj, bd = j, d
            elif d < sd:
                sj, sd = j, d
    return bj, bd, sj, sd


@_jit
def best_two_projected(X, dir_m, level_m, log_depth_m, m_desc, R, t, centre, fx, fy, cx, cy,
                       w_px, h_px, min_cos, n_levels, log_scale, radii, order, left, x0, y0,
                       band_px, tx, ty, t_oct, t_desc, lo, hi, best_j, best_d, second_j,
                       second_d):  # pragma: no cover - compiled
    # the points lo..hi-1; their rows of the outputs (filled with -1 / 0 by the caller)
    for p in range(lo, hi):
        x = X[p, 0] * R[0, 0] + X[p, 1] * R[0, 1] + X[p, 2] * R[0, 2] + t[0]
        y = X[p, 0] * R[1, 0] + X[p, 1] * R[1, 1] + X[p, 2] * R[1, 2] + t[1]
        z = X[p, 0] * R[2, 0] + X[p, 1] * R[2, 1] + X[p, 2] * R[2, 2] + t[2]
        if not z > 0.05:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        if not (u >= 0 and u < w_px and v >= 0 and v < h_px):
            continue
        dx, dy, dz = X[p, 0] - centre[0], X[p, 1] - centre[1], X[p, 2] - centre[2]
        cos = (dx * dir_m[p, 0] + dy * dir_m[p, 1] + dz * dir_m[p, 2]) \
            / np.sqrt(dx * dx + dy * dy + dz * dz)
        level_f = level_m[p] + (log_depth_m[p] - np.log(z)) / log_scale
        if not (cos >= min_cos and level_f > -1.0 and level_f < n_levels):
            continue
        pred = min(max(int(np.rint(level_f)), 0), n_levels - 1)
        best_j[p], best_d[p], second_j[p], second_d[p] = _best_two_at(
            u, v, radii[pred], pred, m_desc, p, order, left, x0, y0, band_px, tx, ty, t_oct,
            t_desc)


@_jit
def best_reprojecting(q_idx, X, uv, R, t, fx, fy, cx, cy, n_query):  # pragma: no cover
    n = q_idx.shape[0]
    err = np.empty(n, np.float32)
    for i in range(n):
        x = X[i, 0] * R[0, 0] + X[i, 1] * R[0, 1] + X[i, 2] * R[0, 2] + t[0]
        y = X[i, 0] * R[1, 0] + X[i, 1] * R[1, 1] + X[i, 2] * R[1, 2] + t[1]
        z = X[i, 0] * R[2, 0] + X[i, 1] * R[2, 1] + X[i, 2] * R[2, 2] + t[2]
        if z > 1e-6:
            k = q_idx[i]
            err[i] = np.float32(np.hypot(fx * x / z + cx - uv[k, 0], fy * y / z + cy - uv[k, 1]))
        else:
            err[i] = np.inf
    key = err.view(np.int32)  # ordered as the errors (all >= 0, NaN last)
    best = np.full(n_query, -1, np.int64)
    for i in range(n):
        k = q_idx[i]
        if best[k] < 0 or key[i] < key[best[k]]:
            best[k] = i
    count = 0
    for k in range(n_query):
        if best[k] >= 0:
            count += 1
    out = np.empty(count, np.int64)
    count = 0
    for k in range(n_query):
        if best[k] >= 0:
            out[count] = best[k]
            count += 1
    return out


@intrinsic
def _ctpop(typingctx, x):  # pragma: no cover - compiled
    """The CPU's population count of a uint64 (LLVM ctpop)."""
    sig = numba.types.uint64(numba.types.uint64)

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return sig, codegen


@_jit
def ivf_scan(q, codes, rows, starts, ends, k, out_d, out_r):  # pragma: no cover - compiled
    # 4 words (256-bit descriptors) unrolled; the current k-th (distance, row) in locals
    for i in range(q.shape[0]):
        q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        n = 0
        worst_d, worst_r = 1 << 30, 0
        for p in range(starts.shape[1]):
            for j in range(starts[i, p], ends[i, p]):
                d = int(_ctpop(q0 ^ codes[j, 0]) + _ctpop(q1 ^ codes[j, 1])
                        + _ctpop(q2 ^ codes[j, 2]) + _ctpop(q3 ^ codes[j, 3]))
                if n == k and d > worst_d:
                    continue
                r = rows[j]
                if n == k and d == worst_d and r > worst_r:
                    continue
                pos = n if n < k else k - 1
                while pos > 0 and (out_d[i, pos - 1] > d
                                   or (out_d[i, pos - 1] == d and out_r[i, pos - 1] > r)):
                    out_d[i, pos] = out_d[i, pos - 1]
                    out_r[i, pos] = out_r[i, pos - 1]
                    pos -= 1
                out_d[i, pos] = d
                out_r[i, pos] = r
                if n < k:
                    n += 1
                if n == k:
                    worst_d, worst_r = out_d[i, k - 1], out_r[i, k - 1]


@_jit
def block_checksums(words, pos, ids, keys, mults, out):  # pragma: no cover - compiled
    w = keys.shape[0]
    for t in range(pos.shape[0]):
        h = np.uint64(ids[t] + 1) * np.uint64(0x9E3779B97F4A7C15)
        base = pos[t] * w
        for i in range(w):
            h += (words[base + i] ^ keys[i]) * mults[i]
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
        out[t] = h


# FAST's circle of 16 pixels around a corner (x, y offsets), in order around it
_RING_X = np.array([0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1], np.int64)
_RING_Y = np.array([3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1, 0, 1, 2, 3], np.int64)


@_jit
def fast_scores(img, xs, ys, out):  # pragma: no cover - compiled
    # per corner: the largest, over the 16 arcs of 9 circle pixels, of the smallest
    # |centre - pixel| on one side (all darker or all brighter), minus 1
    d = np.empty(25, np.int64)
    for i in range(xs.shape[0]):
        x, y = xs[i], ys[i]
        v = np.int64(img[y, x])
        for k in range(16):
            d[k] = v - np.int64(img[y + _RING_Y[k], x + _RING_X[k]])
        for k in range(9):
            d[16 + k] = d[k]
        best = np.int64(-1 << 20)
        for k in range(16):
            lo = d[k]
            hi = d[k]
            for j in range(k + 1, k + 9):
                lo = min(lo, d[j])
                hi = max(hi, d[j])
            best = max(best, lo, -hi)
        out[i] = best - 1


@_jit
def spread_pick(xs, ys, score, n, cell, nx, ny):  # pragma: no cover - compiled
    # reloc.features.orb._spread without sorting: corners in (cell, weakness, index) order by
    # two stable counting sorts, their rank within the cell, then the first n by (rank,
    # weakness, cell, index): every rank below the last one taken, and of that rank the
    # weakest-last, as numpy's two stable argsorts order them
    m = xs.shape[0]
    n_cells = nx * ny
    cid = np.empty(m, np.int64)
    weak = np.empty(m, np.int64)
    for i in range(m):
        cy = min(np.int64(ys[i] / cell), ny - 1)
        cx = min(np.int64(xs[i] / cell), nx - 1)
        cid[i] = cy * nx + cx
        weak[i] = 255 - np.int64(min(max(score[i], np.float32(0)), np.float32(255)))
    by_weak = _counting_order(weak, np.arange(m), 256)
    order = _counting_order(cid, by_weak, n_cells)
    rank = np.empty(m, np.int64)  # of order[t]
    count_of_rank = np.zeros(m + 1, np.int64)
    r = 0
    for t in range(m):
        if t > 0 and cid[order[t]] != cid[order[t - 1]]:
            r = 0
        rank[t] = r
        count_of_rank[r] += 1
        r += 1
    last, below = 0, 0  # the last rank taken, and how many lie below it
    while below + count_of_rank[last] < n:
        below += count_of_rank[last]
        last += 1
    take = np.zeros(m, np.bool_)
    at_last = np.empty(count_of_rank[last], np.int64)  # of rank ``last``, in order
    k = 0
    for t in range(m):
        if rank[t] < last:
            take[order[t]] = True
        elif rank[t] == last:
            at_last[k] = order[t]
            k += 1
    weakest = _counting_order(weak, at_last, 256)
    for t in range(n - below):
        take[weakest[t]] = True
    return np.flatnonzero(take)


@_jit
def _counting_order(key, items, n_keys):  # pragma: no cover - compiled
    # items (indices into key) stably sorted by key[item] in [0, n_keys)
    count = np.zeros(n_keys + 1, np.int64)
    for t in range(items.shape[0]):
        count[key[items[t]] + 1] += 1
    for b in range(n_keys):
        count[b + 1] += count[b]
    out = np.empty(items.shape[0], np.int64)
    for t in range(items.shape[0]):
        b = key[items[t]]
        out[count[b]] = items[t]
        count[b] += 1
    return out


@_jit
def ic_moments(level, xs, ys, umax, out):  # pragma: no cover - compiled
    # intensity-centroid moments (m10, m01) over the disc, row by row: the row at
    # offset v spans u in [-umax[v + r], umax[v + r]]
    r = (umax.shape[0] - 1) // 2
    for i in range(xs.shape[0]):
        x = np.int64(np.rint(xs[i]))
        y = np.int64(np.rint(ys[i]))
        m10 = np.int64(0)
        m01 = np.int64(0)
        for v in range(-r, r + 1):
            row = level[y + v]
            w = umax[v + r]
            s = np.int64(0)
            su = np.int64(0)
            for u in range(-w, w + 1):
                p = np.int64(row[x + u])
                s += p
                su += p * u
            m10 += su
            m01 += v * s
        out[i, 0] = np.float32(m10)
        out[i, 1] = np.float32(m01)


@_jit
def frame_votes(dist, rows, offsets, n_frames, ratio, max_distance, votes
                ):  # pragma: no cover - compiled
    # reloc.retrieval.index.frame_votes' votes: per query list, each frame's best neighbour (least
    # (distance, position)) votes when within max_distance and below ratio x the least
    # distance of the frame's other neighbours, or x the list's last valid distance when
    # it has none; frames by binary search of the rows in offsets
    m, k = dist.shape
    frame = np.empty(k, np.int64)
    dcl = np.empty(k, np.int64)
    for i in range(m):
        n_valid = 0
        for a in range(k):
            dcl[a] = min(np.int64(dist[i, a]), 1023)
            r = rows[i, a]
            if r < 0:
                frame[a] = n_frames
                continue
            n_valid += 1
            lo, hi = 0, offsets.shape[0]  # the last offset <= r
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if offsets[mid] <= r:
                    lo = mid
                else:
                    hi = mid
            frame[a] = lo
        largest = dcl[max(n_valid - 1, 0)]
        for a in range(k):
            f = frame[a]
            if f >= n_frames:
                continue
            best = True
            d2 = np.int64(-1)
            for b in range(k):
                if b == a or frame[b] != f:
                    continue
                if dcl[b] < dcl[a] or (dcl[b] == dcl[a] and b < a):
                    best = False
                    break
                if d2 < 0 or dcl[b] < d2:
                    d2 = dcl[b]
            if d2 < 0:
                d2 = largest
            if best and dcl[a] <= max_distance and dcl[a] < ratio * d2:
                votes[f] += 1


@_jit
def _rotation_of(w):  # pragma: no cover - compiled
    # Rodrigues: the rotation matrix of the rotation vector w (as cv2.Rodrigues)
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    R = np.eye(3)
    if theta < 2.220446049250313e-16:
        return R
    kx, ky, kz = w[0] / theta, w[1] / theta, w[2] / theta
    c, s = np.cos(theta), np.sin(theta)
    c1 = 1.0 - c
    R[0, 0] = c + c1 * kx * kx
    R[0, 1] = c1 * kx * ky - s * kz
    R[0, 2] = c1 * kx * kz + s * ky
    R[1, 0] = c1 * kx * ky + s * kz
    R[1, 1] = c + c1 * ky * ky
    R[1, 2] = c1 * ky * kz - s * kx
    R[2, 0] = c1 * kx * kz - s * ky
    R[2, 1] = c1 * ky * kz + s * kx
    R[2, 2] = c + c1 * kz * kz
    return R


@_jit
def _in_camera(X, i, R, t):  # pragma: no cover - compiled
    # the camera-frame coordinates of world point X[i] under cam_from_world (R, t)
    return (R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0],
            R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1],
            R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2])


@_jit
def _whitening_rows(X, sig, pcov, has_pcov, R, t, fx, fy, w00, w10, w11
                    ):  # pragma: no cover - compiled
    # reloc.core.geometry._whitening at the pose (R, t): W = inverse lower Cholesky factor
    # of sig^2 I + P R C R^T P^T (P the projection Jacobian at the camera-frame point)
    q0 = np.empty(3)
    q1 = np.empty(3)
    for i in range(X.shape[0]):
        s2 = sig[i] * sig[i]
        if not has_pcov:
            w00[i] = 1.0 / sig[i]
            w10[i] = 0.0
            w11[i] = 1.0 / sig[i]
            continue
        x, y, z = _in_camera(X, i, R, t)
        if not z > 1e-6:
            x, y, z = 0.0, 0.0, 1.0
        iz = 1.0 / z
        # rows of d(pixel) / d(world point): q0 = p0 R, q1 = p1 R
        for k in range(3):
            q0[k] = fx * iz * R[0, k] - fx * x * iz * iz * R[2, k]
            q1[k] = fy * iz * R[1, k] - fy * y * iz * iz * R[2, k]
        s00 = 0.0
        s10 = 0.0
        s11 = 0.0
        for a in range(3):
            c0 = 0.0
            c1 = 0.0
            for b in range(3):
                c0 += pcov[i, a, b] * q0[b]
                c1 += pcov[i, a, b] * q1[b]
            s00 += q0[a] * c0
            s10 += q1[a] * c0
            s11 += q1[a] * c1
        s00 += s2
        s11 += s2
        l00 = np.sqrt(s00)
        l10 = s10 / l00
        l11 = np.sqrt(s11 - l10 * l10)
        w00[i] = 1.0 / l00
        w10[i] = -l10 / (l00 * l11)
        w11[i] = 1.0 / l11


@_jit
def _normal_equations(X, uv, w00, w10, w11, wts, use, R, t, fx, fy, cx, cy, delta, huber
                      ):  # pragma: no cover - compiled
    # sum over the used points in front of the camera of the (Huber-weighted, with huber)
    # whitened Jacobian products J^T J, J^T r and r^T r (weights wts only), and their count
    H = np.zeros((6, 6))
    g = np.zeros(6)
    j0 = np.empty(6)
    j1 = np.empty(6)
    rss = 0.0
    n_used = 0
    for i in range(X.shape[0]):
        if not use[i]:
            continue
        x, y, z = _in_camera(X, i, R, t)
        if not z > 1e-6:
            continue
        n_used += 1
        iz = 1.0 / z
        r0 = fx * x / z + cx - uv[i, 0]
        r1 = fy * y / z + cy - uv[i, 1]
        ru0 = w00[i] * r0
        ru1 = w10[i] * r0 + w11[i] * r1
        # rows p of d(pixel)/dX: d/dv = p, d/dw = X x p
        p00, p02 = fx * iz, -fx * x * iz * iz
        p11, p12 = fy * iz, -fy * y * iz * iz
        a0 = y * p02
        a1 = z * p00 - x * p02
        a2 = -y * p00
        b0 = y * p12 - z * p11
        b1 = -x * p12
        b2 = x * p11
        j0[0], j0[1], j0[2], j0[3], j0[4], j0[5] = a0, a1, a2, p00, 0.0, p02
        j1[0], j1[1], j1[2], j1[3], j1[4], j1[5] = b0, b1, b2, 0.0, p11, p12
        for k in range(6):
            j1[k] = w10[i] * j0[k] + w11[i] * j1[k]
            j0[k] = w00[i] * j0[k]
        w = wts[i]
        if huber:
            e = np.sqrt(ru0 * ru0 + ru1 * ru1)
            w *= 1.0 if e <= delta else delta / max(e, 1e-12)
        rss += wts[i] * (ru0 * ru0 + ru1 * ru1)
        for a in range(6):
            g[a] += w * (j0[a] * ru0 + j1[a] * ru1)
            for b in range(a, 6):
                H[a, b] += w * (j0[a] * j0[b] + j1[a] * j1[b])
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, rss, n_used


@_jit
def refine_pose(X, uv, sig, wts, pcov, has_pcov, R, t, fx, fy, cx, cy, chi2, rounds,
                iterations, inl, info):  # pragma: no cover - compiled
    # reloc.core.geometry.refine_pose (its numpy twin): rounds of whitening at the round's
    # pose, Gauss-Newton steps on the inliers, re-classification; the pose, the inliers
    # (in inl) and the information matrix of the final inliers (in info) with the
    # residuals' reduced chi-square scale
    R = R.copy()
    t = t.copy()
    n = X.shape[0]
    delta = np.sqrt(chi2)
    w00 = np.empty(n)
    w10 = np.empty(n)
    w11 = np.empty(n)
    for i in range(n):
        inl[i] = True
    for _ in range(rounds):
        _whitening_rows(X, sig, pcov, has_pcov, R, t, fx, fy, w00, w10, w11)
        converged = False
        for _ in range(iterations):
            H, g, _, n_used = _normal_equations(X, uv, w00, w10, w11, wts, inl, R, t, fx, fy,
                                                cx, cy, delta, True)
            if n_used < 4:
                break
            for a in range(6):
                H[a, a] += 1e-9
            try:
                step = -np.linalg.solve(H, g)
            except Exception:  # noqa: BLE001 - singular: stop, as the twin does
                break
            dR = _rotation_of(step[:3])
            R = dR @ R
            t = dR @ t + step[3:]
            if np.abs(step).max() < 1e-7:
                converged = True
                break
        settled = converged
        n_inl = 0
        for i in range(n):
            x, y, z = _in_camera(X, i, R, t)
            new = False
            if z > 1e-6:
                r0 = fx * x / z + cx - uv[i, 0]
                r1 = fy * y / z + cy - uv[i, 1]
                new = (r0 * r0 + r1 * r1) / (sig[i] * sig[i]) <= chi2
            if new != inl[i]:
                settled = False
            inl[i] = new
            n_inl += new
        if settled or n_inl < 4:
            break
    _whitening_rows(X, sig, pcov, has_pcov, R, t, fx, fy, w00, w10, w11)
    H, _, rss, n_used = _normal_equations(X, uv, w00, w10, w11, wts, inl, R, t, fx, fy, cx,
                                          cy, delta, False)
    for a in range(6):
        for b in range(6):
            info[a, b] = H[a, b]
    return R, t, rss
