"""The compiled inner loop: per-point residuals, Jacobians and robust weights reduced into (H, b, e).

One kernel runs every method; each method has its own residual function (``_res_*``), picked per
point by an integer the factor passes (a predictable branch, one compiled and cached function).
Points are split into one range per thread (pool.py), each reduced into its own (H, b) by the kernel
with the GIL released, summed at the end. ``search_linearize_range`` first finds each source point's
nearest target point in the compiled k-d tree (kdtree.py) within the maximum distance, in the same
thread, so an iteration is one pass with no index arrays crossing into Python.
Parameters are ``dx = [rotation, translation(, log-scale)]`` of a left perturbation ``Exp(dx) T``,
except FGICP, which differentiates its own ``x = [translation, Euler zyx]`` (see factors.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.geometry.compiled import inv3_symmetric, neighbour_covariance_into
from mapfuse.registration.kdtree import _STACK, knn_one, nearest_one
from mapfuse.registration.pool import MIN_POINTS_PER_THREAD, resolve_threads, run_ranges  # noqa: F401

P2P, P2PLANE, PLANE2PLANE, GICP, FGICP = 0, 1, 2, 3, 4
KERNEL_IDS = {"none": 0, "huber": 1, "cauchy": 2, "geman_mcclure": 3, "tls": 4}


@njit(cache=True, inline="always")
def _weight(r, kernel, c):
    if kernel == 0:
        return 1.0
    if kernel == 1:
        return 1.0 if r <= c else c / max(r, 1e-300)
    if kernel == 2:
        return 1.0 / (1.0 + (r / c) ** 2)
    if kernel == 3:
        return 1.0 / (1.0 + (r / c) ** 2) ** 2
    return 1.0 if r <= c else 0.0


@njit(cache=True, inline="always")
def _point_jacobian(q, J, dof):
    """d(Exp(dx) q)/d dx = [-[q]x, I(, q)] into rows 0..2 of J."""
    J[0, 0] = 0.0
    J[0, 1] = q[2]
    J[0, 2] = -q[1]
    J[1, 0] = -q[2]
    J[1, 1] = 0.0
    J[1, 2] = q[0]
    J[2, 0] = q[1]
    J[2, 1] = -q[0]
    J[2, 2] = 0.0
    for a in range(3):
        for k in range(3):
            J[a, 3 + k] = 1.0 if a == k else 0.0
        if dof == 7:
            J[a, 6] = q[a]


@njit(cache=True, inline="always")
def _res_plane(q, y, n, J, dof, r, Jr):
    """Point-to-plane: one row, n . (q - y)."""
    _point_jacobian(q, J, dof)
    r[0] = n[0] * (q[0] - y[0]) + n[1] * (q[1] - y[1]) + n[2] * (q[2] - y[2])
    for k in range(dof):
        Jr[0, k] = n[0] * J[0, k] + n[1] * J[1, k] + n[2] * J[2, k]


@njit(cache=True, inline="always")
def _res_symmetric(q, y, ns, nt, J, dof, r, Jr):
    """Plane-to-plane (symmetric): n = (ns + nt) / |ns + nt| with ns the rotated source normal, nt the
    target normal flipped to agree with it; the Jacobian includes how n turns with the rotation."""
    dot = ns[0] * nt[0] + ns[1] * nt[1] + ns[2] * nt[2]
    sgn = 1.0 if dot + 1e-12 >= 0.0 else -1.0
    m0, m1, m2 = ns[0] + sgn * nt[0], ns[1] + sgn * nt[1], ns[2] + sgn * nt[2]
    norm = max(np.sqrt(m0 * m0 + m1 * m1 + m2 * m2), 1e-12)
    n0, n1, n2 = m0 / norm, m1 / norm, m2 / norm
    d0, d1, d2 = q[0] - y[0], q[1] - y[1], q[2] - y[2]
    r[0] = n0 * d0 + n1 * d1 + n2 * d2
    _point_jacobian(q, J, dof)
    for k in range(dof):
        Jr[0, k] = n0 * J[0, k] + n1 * J[1, k] + n2 * J[2, k]
    # d n / d w = (I - n n^T) / |m| (-[ns]x);  d r / d w = d^T (d n / d w)
    pd = n0 * d0 + n1 * d1 + n2 * d2
    u0, u1, u2 = (d0 - pd * n0) / norm, (d1 - pd * n1) / norm, (d2 - pd * n2) / norm
    # u^T (-[ns]x) = (ns x u)^T ... -[ns]x w = w x ns, so u . (w x ns) = w . (ns x u)
    Jr[0, 0] += ns[1] * u2 - ns[2] * u1
    Jr[0, 1] += ns[2] * u0 - ns[0] * u2
    Jr[0, 2] += ns[0] * u1 - ns[1] * u0


@njit(cache=True, inline="always")
def _gicp_rigid(q, r, M, w, H, b, want_h):
    """w r^T M r, and w J^T M J / w J^T M r into H / b (upper triangle), for the rigid GICP Jacobian
    J = [-[q]x, I] in closed form: J_rot^T v = q x v, so b = [q x Mr, Mr], the rotation-translation
    block K has columns q x M[:, c], the rotation block rows q x K[a, :], the translation block M."""
    Mr0 = M[0, 0] * r[0] + M[0, 1] * r[1] + M[0, 2] * r[2]
    Mr1 = M[1, 0] * r[0] + M[1, 1] * r[1] + M[1, 2] * r[2]
    Mr2 = M[2, 0] * r[0] + M[2, 1] * r[1] + M[2, 2] * r[2]
    e = w * (r[0] * Mr0 + r[1] * Mr1 + r[2] * Mr2)
    if not want_h:
        return e
    q0, q1, q2 = q[0], q[1], q[2]
    b[0] += w * (q1 * Mr2 - q2 * Mr1)
    b[1] += w * (q2 * Mr0 - q0 * Mr2)
    b[2] += w * (q0 * Mr1 - q1 * Mr0)
    b[3] += w * Mr0
    b[4] += w * Mr1
    b[5] += w * Mr2
    K = np.empty((3, 3))
    for c in range(3):
        K[0, c] = q1 * M[2, c] - q2 * M[1, c]
        K[1, c] = q2 * M[0, c] - q0 * M[2, c]
        K[2, c] = q0 * M[1, c] - q1 * M[0, c]
        H[0, 3 + c] += w * K[0, c]
        H[1, 3 + c] += w * K[1, c]
        H[2, 3 + c] += w * K[2, c]
    for a in range(3):
        # row a of the rotation block: q x K[a, :]; only the upper triangle is kept
        h0 = q1 * K[a, 2] - q2 * K[a, 1]
        h1 = q2 * K[a, 0] - q0 * K[a, 2]
        h2 = q0 * K[a, 1] - q1 * K[a, 0]
        if a == 0:
            H[0, 0] += w * h0
        if a <= 1:
            H[a, 1] += w * h1
        H[a, 2] += w * h2
    H[3, 3] += w * M[0, 0]
    H[3, 4] += w * M[0, 1]
    H[3, 5] += w * M[0, 2]
    H[4, 4] += w * M[1, 1]
    H[4, 5] += w * M[1, 2]
    H[5, 5] += w * M[2, 2]
    return e


@njit(cache=True, inline="always")
def _fgicp(r, Jr, M, w, H, b, want_h):
    """As ``_gicp_rigid`` for FGICP's J = [-I | B] (B = Jr[:, 3:]): b = [-Mr, B^T Mr], H = [[M, -MB],
    [., B^T M B]] (upper triangle)."""
    Mr0 = M[0, 0] * r[0] + M[0, 1] * r[1] + M[0, 2] * r[2]
    Mr1 = M[1, 0] * r[0] + M[1, 1] * r[1] + M[1, 2] * r[2]
    Mr2 = M[2, 0] * r[0] + M[2, 1] * r[1] + M[2, 2] * r[2]
    e = w * (r[0] * Mr0 + r[1] * Mr1 + r[2] * Mr2)
    if not want_h:
        return e
    b[0] -= w * Mr0
    b[1] -= w * Mr1
    b[2] -= w * Mr2
    MB = np.empty((3, 3))
    for k in range(3):
        B0, B1, B2 = Jr[0, 3 + k], Jr[1, 3 + k], Jr[2, 3 + k]
        b[3 + k] += w * (B0 * Mr0 + B1 * Mr1 + B2 * Mr2)
        for a in range(3):
            MB[a, k] = M[a, 0] * B0 + M[a, 1] * B1 + M[a, 2] * B2
            H[a, 3 + k] -= w * MB[a, k]
    for a in range(3):
        for c in range(a, 3):
            H[a, c] += w * M[a, c]
    for k in range(3):
        for l in range(k, 3):
            H[3 + k, 3 + l] += w * (Jr[0, 3 + k] * MB[0, l] + Jr[1, 3 + k] * MB[1, l] + Jr[2, 3 + k] * MB[2, l])
    return e


@njit(cache=True, nogil=True)
def linearize_range(lo, hi, method, T, src, idx, valid, tgt, src_normals, tgt_normals, src_covs, tgt_covs, dR,
                    kernel, kernel_scale, weights, reuse_weights, infos, reuse_infos, dof, want_h):
    """(H, b, e, rows) over source points lo..hi-1: sum w J^T M J, sum w J^T M r, sum w r^T M r and the
    residual row count.

    ``weights`` (n,) and ``infos`` (n, 3, 3) are written for the valid points, or read when
    ``reuse_*`` is set (the error of a linearisation's own weights and GICP information matrices)."""
    sR = T[:3, :3]
    t = T[:3, 3]
    # R (without the scale) rotates source normals; s^2 scales source covariances
    s = np.cbrt(np.linalg.det(sR))
    R = sR / s
    q = np.empty(3)
    ns = np.empty(3)
    J = np.zeros((3, dof))
    Jr = np.zeros((3, dof))
    r = np.zeros(3)
    M = np.zeros((3, 3))
    MJ = np.zeros((3, dof))
    Mr = np.zeros(3)
    C = np.empty((3, 3))
    RC = np.empty((3, 3))
    s2 = s * s
    H = np.zeros((dof, dof))
    b = np.zeros(dof)
    e = 0.0
    cnt = 0
    for i in range(lo, hi):
        if not valid[i]:
            continue
        j = idx[i]
        p = src[i]
        y = tgt[j]
        for a in range(3):
            q[a] = sR[a, 0] * p[0] + sR[a, 1] * p[1] + sR[a, 2] * p[2] + t[a]
        nrow = 3
        if method == P2P or method == GICP:  # the point difference (GICP weighs it below)
            _point_jacobian(q, J, dof)
            for a in range(3):
                r[a] = q[a] - y[a]
                for k in range(dof):
                    Jr[a, k] = J[a, k]
        elif method == P2PLANE:
            nrow = 1
            _res_plane(q, y, tgt_normals[j], J, dof, r, Jr)
        elif method == PLANE2PLANE:
            nrow = 1
            for a in range(3):
                ns[a] = R[a, 0] * src_normals[i, 0] + R[a, 1] * src_normals[i, 1] + R[a, 2] * src_normals[i, 2]
            _res_symmetric(q, y, ns, tgt_normals[j], J, dof, r, Jr)
        else:  # FGICP: r = y - (R p + t), J = [-I, -(dR_k p)]
            for a in range(3):
                r[a] = y[a] - q[a]
                for k in range(3):
                    Jr[a, k] = -1.0 if a == k else 0.0
                    Jr[a, 3 + k] = -(dR[k, a, 0] * p[0] + dR[k, a, 1] * p[1] + dR[k, a, 2] * p[2])
        if method == GICP or method == FGICP:
            if reuse_infos:
                for a in range(3):
                    for k in range(3):
                        M[a, k] = infos[i, a, k]
            else:
                Cs = src_covs[i]
                Ct = tgt_covs[j]
                # C = Ct + s^2 (R Cs) R^T, symmetric
                for a in range(3):
                    for v in range(3):
                        RC[a, v] = R[a, 0] * Cs[0, v] + R[a, 1] * Cs[1, v] + R[a, 2] * Cs[2, v]
                for a in range(3):
                    for k in range(a, 3):
                        C[a, k] = Ct[a, k] + s2 * (RC[a, 0] * R[k, 0] + RC[a, 1] * R[k, 1] + RC[a, 2] * R[k, 2])
                        C[k, a] = C[a, k]
                inv3_symmetric(C, M)
                for a in range(3):
                    for k in range(3):
                        infos[i, a, k] = M[a, k]
        else:
            for a in range(3):
                for k in range(3):
                    M[a, k] = 1.0 if a == k else 0.0
        if reuse_weights:
            w = weights[i]
        else:
            mag = 0.0
            for a in range(nrow):
                mag += r[a] * r[a]
            w = _weight(np.sqrt(mag), kernel, kernel_scale)
            weights[i] = w
        if w == 0.0:
            continue
        if method == GICP and dof == 6:
            e += _gicp_rigid(q, r, M, w, H, b, want_h)
            cnt += 3
            continue
        if method == FGICP:
            e += _fgicp(r, Jr, M, w, H, b, want_h)
            cnt += 3
            continue
        for a in range(nrow):
            acc = 0.0
            for u in range(nrow):
                acc += M[a, u] * r[u]
            Mr[a] = acc
            for k in range(dof):
                acc = 0.0
                for u in range(nrow):
                    acc += M[a, u] * Jr[u, k]
                MJ[a, k] = acc
        for a in range(nrow):
            e += w * r[a] * Mr[a]
        cnt += nrow
        if want_h:
            for k in range(dof):
                acc = 0.0
                for a in range(nrow):
                    acc += Jr[a, k] * Mr[a]
                b[k] += w * acc
                for l in range(k, dof):
                    acc = 0.0
                    for a in range(nrow):
                        acc += Jr[a, k] * MJ[a, l]
                    H[k, l] += w * acc
    for k in range(dof):
        for l in range(k + 1, dof):
            H[l, k] = H[k, l]
    return H, b, e, cnt


@njit(cache=True, nogil=True)
def search_linearize_range(lo, hi, max_d2, tree_pts, perm, start, end, tdim, split, left, right, hints, d2, method,
                           T, src, idx, valid, tgt, src_normals, tgt_normals, src_covs, tgt_covs, dR, kernel,
                           kernel_scale, weights, reuse_weights, infos, reuse_infos, dof, want_h):
    """Nearest target point of source points lo..hi-1 moved by T (idx, d2, valid written; beyond the
    maximum distance: -1, inf, False), then ``linearize_range`` over them. ``hints``: the previous
    search's matches (-1: none), which only speed the search up."""
    stack_node = np.empty(_STACK, np.int64)
    stack_bound = np.empty(_STACK)
    sR = T[:3, :3]
    t = T[:3, 3]
    for i in range(lo, hi):
        p = src[i]
        q0 = sR[0, 0] * p[0] + sR[0, 1] * p[1] + sR[0, 2] * p[2] + t[0]
        q1 = sR[1, 0] * p[0] + sR[1, 1] * p[1] + sR[1, 2] * p[2] + t[1]
        q2 = sR[2, 0] * p[0] + sR[2, 1] * p[1] + sR[2, 2] * p[2] + t[2]
        h = hints[i]
        hd = np.inf
        if h >= 0:
            y = tgt[h]
            hd = (q0 - y[0]) ** 2 + (q1 - y[1]) ** 2 + (q2 - y[2]) ** 2
        j, d = nearest_one(q0, q1, q2, max_d2, tree_pts, perm, start, end, tdim, split, left, right,
                           stack_node, stack_bound, h, hd)
        idx[i] = j if j >= 0 else 0
        d2[i] = d
        valid[i] = j >= 0
    return linearize_range(lo, hi, method, T, src, idx, valid, tgt, src_normals, tgt_normals, src_covs, tgt_covs,
                           dR, kernel, kernel_scale, weights, reuse_weights, infos, reuse_infos, dof, want_h)


@njit(cache=True, nogil=True)
def covariance_range(lo, hi, points, k, tree_pts, perm, start, end, tdim, split, left, right, out):
    """3x3 covariance of each point's k nearest neighbours (itself included), about their mean, computed
    relative to the point and divided by k (as ``geometry.compiled.covariance_kernel``)."""
    stack_node = np.empty(_STACK, np.int64)
    stack_bound = np.empty(_STACK)
    nb = np.empty(k, np.int64)
    nd = np.empty(k)
    prev_r = np.inf
    for s in range(lo, hi):
        # in the tree's order: consecutive queries are neighbours and walk the same branches (cache)
        i = perm[s]
        x0, x1, x2 = points[i, 0], points[i, 1], points[i, 2]
        bound = np.inf
        if s > lo:
            # the previous query's k neighbours lie within its k-th distance + the step from it: a bound
            # that prunes from the root on (exact: at least k points are that close)
            j = perm[s - 1]
            step = np.sqrt((x0 - points[j, 0]) ** 2 + (x1 - points[j, 1]) ** 2 + (x2 - points[j, 2]) ** 2)
            bound = (prev_r + step) ** 2 * (1.0 + 1e-9) + 1e-300
        cnt = knn_one(x0, x1, x2, k, tree_pts, perm, start, end, tdim, split, left, right, stack_node, stack_bound,
                      nb, nd, bound)
        if cnt < k:  # rounding at the bound: search again without it
            cnt = knn_one(x0, x1, x2, k, tree_pts, perm, start, end, tdim, split, left, right, stack_node,
                          stack_bound, nb, nd)
        prev_r = np.sqrt(nd[cnt - 1])
        neighbour_covariance_into(points, x0, x1, x2, nb, cnt, k, out, i)


def _reduce(parts):
    if len(parts) == 1:
        H, b, e, rows = parts[0]
        return H, b, float(e), int(rows)
    H = sum(p[0] for p in parts)
    b = sum(p[1] for p in parts)
    return H, b, float(sum(p[2] for p in parts)), int(sum(p[3] for p in parts))


def linearize(num_threads: int, *args):
    """``linearize_range`` over all source points (args[2]), split across ``num_threads`` (0: all cores)."""
    return _reduce(run_ranges(num_threads, len(args[2]), linearize_range, *args))


def search_linearize(num_threads: int, max_d2: float, tree, hints, d2, *args):
    """``search_linearize_range`` over all source points (args[2]) with the target's :class:`KdTree`."""
    return _reduce(run_ranges(num_threads, len(args[2]), search_linearize_range, max_d2, *tree.arrays, hints, d2,
                              *args))


def covariances(num_threads: int, points, k: int, tree) -> np.ndarray:
    """(n, 3, 3) k-NN covariances of ``points`` (those the tree was built on)."""
    out = np.empty((len(points), 3, 3))
    run_ranges(num_threads, len(points), covariance_range, points, int(k), *tree.arrays, out)
    return out


@njit(cache=True, nogil=True)
def eigen_normals(covs):
    """Ascending eigenvalues (trigonometric closed form) and unit normals (largest cross product of two
    rows of C - l0 I) of each covariance in one pass, as ``geometry.neighbors.symmetric_eigenvalues`` /
    ``normals_from_covariances`` compute them; ``weak`` marks repeated smallest eigenvalues, whose
    normal the caller takes from LAPACK."""
    n = covs.shape[0]
    eig = np.empty((n, 3))
    normals = np.empty((n, 3))
    weak = np.zeros(n, np.bool_)
    for i in range(n):
        a00, a11, a22 = covs[i, 0, 0], covs[i, 1, 1], covs[i, 2, 2]
        a01, a02, a12 = covs[i, 0, 1], covs[i, 0, 2], covs[i, 1, 2]
        q = (a00 + a11 + a22) / 3.0
        p1 = a01 * a01 + a02 * a02 + a12 * a12
        p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
        p = np.sqrt(max(p2 / 6.0, 0.0))
        safe = p if p > 1e-300 else 1.0
        b00, b11, b22 = (a00 - q) / safe, (a11 - q) / safe, (a22 - q) / safe
        b01, b02, b12 = a01 / safe, a02 / safe, a12 / safe
        r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
        phi = np.arccos(min(max(r, -1.0), 1.0)) / 3.0
        l_max = q + 2.0 * p * np.cos(phi)
        l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
        eig[i, 0], eig[i, 1], eig[i, 2] = l_min, 3.0 * q - l_max - l_min, l_max
        m00, m11, m22 = a00 - l_min, a11 - l_min, a22 - l_min
        # rows of M = C - l0 I: (m00 a01 a02), (a01 m11 a12), (a02 a12 m22)
        c0 = (a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01)
        c1 = (a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02)
        c2 = (m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02)
        n0 = c0[0] ** 2 + c0[1] ** 2 + c0[2] ** 2
        n1 = c1[0] ** 2 + c1[1] ** 2 + c1[2] ** 2
        n2 = c2[0] ** 2 + c2[1] ** 2 + c2[2] ** 2
        best, nb = c0, n0
        if n1 > nb:
            best, nb = c1, n1
        if n2 > nb:
            best, nb = c2, n2
        nn = np.sqrt(nb)
        scale = max(l_max, 1e-300)
        if nn <= 1e-10 * scale * scale:
            weak[i] = True
            nn = 1.0
        normals[i, 0], normals[i, 1], normals[i, 2] = best[0] / nn, best[1] / nn, best[2] / nn
    return eig, normals, weak


@njit(cache=True, nogil=True)
def gicp_regularise(covs, eig, normals, eps):
    """C / l_max + max(eps - l0 / l_max, 0) n n^T (the GICP covariance of prepared.py); ``line`` marks
    the points whose middle eigenvalue is below the floor too (the caller lifts both by eigen-decomposition)."""
    n = covs.shape[0]
    out = np.empty((n, 3, 3))
    line = np.zeros(n, np.bool_)
    for i in range(n):
        wmax = max(eig[i, 2], 1e-300)
        lift = max(eps - eig[i, 0] / wmax, 0.0)
        for a in range(3):
            for b in range(3):
                out[i, a, b] = covs[i, a, b] / wmax + lift * normals[i, a] * normals[i, b]
        line[i] = eig[i, 1] / wmax < eps
    return out, line
