# ruff: noqa: UP018, RUF046, F811  (Warp needs int(0) to declare a variable mutated in a dynamic loop; load and store are Warp overloads, one per dtype)
"""Warp kernels of one EK-PHD step over a ragged batch of UEs (float64).

Layout: UE b owns components ``comp_off[b]:comp_off[b+1]``, detections
``det_off[b]:det_off[b+1]`` and pairs ``pair_off[b]:pair_off[b+1]`` with
pair_off = prefix sum of J_b M_b; pair p of UE b is (i, j) = divmod(p, M_b) (row-major, as
numpy's (J, M) matrices). A thread finds its UE by a binary search of the offsets. Arrays
may be longer than their offsets' last entry (a capacity): threads past it return, and
kernels after a stage that ran out of capacity return once ``status[0]`` is set.

Each kernel's numpy twin is named in its docstring; the kernels follow the twins' operation
order so that results agree to rounding.
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

REFLECTOR = wp.constant(1)  # radarmap.landmark.LandmarkType.REFLECTOR
PI = wp.constant(wp.float64(math.pi))
TWO_PI = wp.constant(wp.float64(2.0 * math.pi))
MIN_RANGE = wp.constant(wp.float64(1e-6))  # radarmap.filter.models._MIN_RANGE_M

f64 = wp.float64
i32 = wp.int32
i64 = wp.int64
vec2d = wp.vec2d
mat22d = wp.mat22d


# Unchecked element access for the reduction's inner loops and the fused step: ``a.data[i]``
# of a contiguous array (every array these kernels get is one of ours or made contiguous by
# batch.DeviceMixtureBatch.step). Warp's own a[i] also folds negative indices and multiplies
# by the array's runtime stride: ~8 integer instructions per access where this is one; the
# fused kernel executed a third fewer instructions without them (H100, bench/RESULTS.md).
# Debug builds' bounds checks do not cover these accesses.
_LOAD = "return a.data[i];"
_STORE = "a.data[i] = v;"


@wp.func_native(_LOAD)
def load(a: wp.array(dtype=f64), i: int) -> f64: ...


@wp.func_native(_LOAD)
def load(a: wp.array(dtype=vec2d), i: int) -> vec2d: ...


@wp.func_native(_LOAD)
def load(a: wp.array(dtype=mat22d), i: int) -> mat22d: ...


@wp.func_native(_LOAD)
def load(a: wp.array(dtype=i32), i: int) -> i32: ...


@wp.func_native(_LOAD)
def load(a: wp.array(dtype=i64), i: int) -> i64: ...


@wp.func_native("return a.data[i * a.shape[1] + j];")
def load(a: wp.array2d(dtype=wp.uint64), i: int, j: int) -> wp.uint64: ...


@wp.func_native(_STORE)
def store(a: wp.array(dtype=f64), i: int, v: f64): ...


@wp.func_native(_STORE)
def store(a: wp.array(dtype=vec2d), i: int, v: vec2d): ...


@wp.func_native(_STORE)
def store(a: wp.array(dtype=mat22d), i: int, v: mat22d): ...


@wp.func_native(_STORE)
def store(a: wp.array(dtype=i32), i: int, v: i32): ...


@wp.func_native(_STORE)
def store(a: wp.array(dtype=i64), i: int, v: i64): ...


@wp.func_native("a.data[i * a.shape[1] + j] = v;")
def store(a: wp.array2d(dtype=wp.uint64), i: int, j: int, v: wp.uint64): ...


@wp.func
def owner(offsets: wp.array(dtype=i32), k: int) -> int:
    """The UE b with offsets[b] <= k < offsets[b+1]."""
    return wp.lower_bound(offsets, k + 1) - 1


@wp.func
def used(offsets: wp.array(dtype=i32), k: int) -> bool:
    """Whether row k is in use (arrays may be longer than offsets[-1], their capacity)."""
    return k < offsets[offsets.shape[0] - 1]


@wp.func
def pair_indices(
    pair_off: wp.array(dtype=i32),
    comp_off: wp.array(dtype=i32),
    det_off: wp.array(dtype=i32),
    t: int,
) -> tuple[int, int, int]:
    """(UE b, component i, detection j) of pair row t (rows of a UE are row-major (i, j))."""
    b = owner(pair_off, t)
    p = t - pair_off[b]
    n_det = det_off[b + 1] - det_off[b]
    return b, comp_off[b] + p // n_det, det_off[b] + p % n_det


@wp.func
def overflowed(status: wp.array(dtype=i32)) -> bool:
    """Whether an earlier stage of this step ran out of capacity (the step is then redone)."""
    return status[0] != 0


@wp.func
def wrap_angle(a: f64) -> f64:
    """models.wrap_angle: numpy's mod(a + pi, 2 pi) - pi, with -pi mapped to pi.

    For x = a + pi in [-2 pi, 4 pi) (every difference of two azimuths in [-pi, pi]) numpy's
    mod is x, x - 2 pi (exact there: Sterbenz) or x + 2 pi, so fmod, a slow loop on CPUs
    and GPUs alike, runs only outside that range; the results are equal bit for bit."""
    x = a + PI
    r = x
    if x >= TWO_PI and x < f64(2.0) * TWO_PI:
        r = x - TWO_PI
    elif x < f64(0.0) and x >= -TWO_PI:
        r = x + TWO_PI
    elif x < -TWO_PI or x >= TWO_PI:
        r = wp.mod(x, TWO_PI)  # fmod: sign of the dividend
        if r < f64(0.0):
            r = r + TWO_PI
    if r == f64(0.0):
        r = f64(0.0)
    w = r - PI
    if w == -PI:
        w = PI
    return w


@wp.func
def inverse22(A: mat22d) -> mat22d:
    """The closed-form inverse of a 2x2 matrix."""
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return mat22d(A[1, 1] / det, -A[0, 1] / det, -A[1, 0] / det, A[0, 0] / det)


@wp.func
def predict_component(
    m: vec2d, P: mat22d, landmark_type: int, prev: vec2d, now: vec2d, exact: int
) -> tuple[vec2d, mat22d]:
    """predictor.py for one component: a reflector moves with the UE, a scatterer stays.

    Reflector: u_check = d / r, u = [-u_check_y, u_check_x], v = now - prev, t = v^T u,
    f(m) = m + t u, F = I - (t / r) u_check u^T [- (v^T u_check / r) u u^T if exact];
    P = F P F^T. Scatterer: m and P unchanged.
    """
    if landmark_type != REFLECTOR:
        return m, P
    dx = m[0] - prev[0]
    dy = m[1] - prev[1]
    r = wp.max(wp.sqrt(dx * dx + dy * dy), MIN_RANGE)
    c0 = dx / r
    c1 = dy / r
    u0 = -c1
    u1 = c0
    v0 = now[0] - prev[0]
    v1 = now[1] - prev[1]
    t = u0 * v0 + u1 * v1
    a = t / r
    F = mat22d(
        f64(1.0) - a * (c0 * u0), f64(0.0) - a * (c0 * u1),
        f64(0.0) - a * (c1 * u0), f64(1.0) - a * (c1 * u1),
    )  # fmt: skip
    if exact != 0:
        e = (c0 * v0 + c1 * v1) / r
        F = mat22d(
            F[0, 0] - e * (u0 * u0), F[0, 1] - e * (u0 * u1),
            F[1, 0] - e * (u1 * u0), F[1, 1] - e * (u1 * u1),
        )  # fmt: skip
    return vec2d(m[0] + t * u0, m[1] + t * u1), (F @ P) @ wp.transpose(F)


@wp.func
def update_terms(
    m: vec2d, P: mat22d, now: vec2d, noise: mat22d
) -> tuple[vec2d, mat22d, mat22d, mat22d, mat22d, f64]:
    """updater.component_terms for one predicted component at the UE position ``now``:
    h = [r, atan2(dy, dx)], H = [[dx/r, dy/r], [-dy/r^2, dx/r^2]], S = H P H^T + Sigma,
    K = P H^T S^-1, P_post = sym(P - K S K^T), log_norm = -log(2 pi sqrt(det S)); returns
    (h, S, S^-1, K, P_post, log_norm)."""
    dx = m[0] - now[0]
    dy = m[1] - now[1]
    r2 = wp.max(dx * dx + dy * dy, MIN_RANGE * MIN_RANGE)
    r = wp.sqrt(r2)
    H = mat22d(dx / r, dy / r, -dy / r2, dx / r2)
    PHt = P @ wp.transpose(H)
    S = H @ PHt + noise
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    S_inv = mat22d(S[1, 1] / det, -S[0, 1] / det, -S[1, 0] / det, S[0, 0] / det)
    K = PHt @ S_inv
    P_post = P - (K @ S) @ wp.transpose(K)
    P_post = f64(0.5) * (P_post + wp.transpose(P_post))
    return vec2d(r, wp.atan2(dy, dx)), S, S_inv, K, P_post, -wp.log(f64(2.0) * PI * wp.sqrt(det))


@wp.func
def innovation(z: vec2d, h: vec2d) -> vec2d:
    """nu = [z_d - h_d, wrap(z_theta - h_theta)]."""
    return vec2d(z[0] - h[0], wrap_angle(z[1] - h[1]))


@wp.func
def mahalanobis2(nu: vec2d, S_inv: mat22d) -> f64:
    """d2 = nu^T S^-1 nu, in updater.pair_likelihoods' operation order."""
    return (
        S_inv[0, 0] * (nu[0] * nu[0])
        + (S_inv[0, 1] + S_inv[1, 0]) * nu[0] * nu[1]
        + S_inv[1, 1] * (nu[1] * nu[1])
    )


@wp.kernel
def predict_terms_kernel(
    comp_off: wp.array(dtype=i32),
    weights: wp.array(dtype=f64),
    means: wp.array(dtype=vec2d),
    covs: wp.array(dtype=mat22d),
    types: wp.array(dtype=i32),
    ue_prev: wp.array(dtype=vec2d),
    has_prev: wp.array(dtype=i32),
    ue: wp.array(dtype=vec2d),
    noise: mat22d,
    survival: f64,
    exact: i32,
    w_pred: wp.array(dtype=f64),
    m_pred: wp.array(dtype=vec2d),
    P_pred: wp.array(dtype=mat22d),
    h_out: wp.array(dtype=vec2d),
    S_out: wp.array(dtype=mat22d),
    S_inv_out: wp.array(dtype=mat22d),
    K_out: wp.array(dtype=mat22d),
    P_post_out: wp.array(dtype=mat22d),
    log_norm_out: wp.array(dtype=f64),
):
    """Prediction (predictor.py, :func:`predict_component`, w = P_S w) and per-component
    update terms (updater.component_terms, :func:`update_terms`) of component k."""
    k = wp.tid()
    if not used(comp_off, k):
        return
    b = owner(comp_off, k)
    now = ue[b]
    prev = now
    if has_prev[b] != 0:
        prev = ue_prev[b]
    m, P = predict_component(means[k], covs[k], types[k], prev, now, exact)
    w_pred[k] = survival * weights[k]
    m_pred[k] = m
    P_pred[k] = P
    h, S, S_inv, K, P_post, log_norm = update_terms(m, P, now, noise)
    h_out[k] = h
    S_out[k] = S
    S_inv_out[k] = S_inv
    K_out[k] = K
    P_post_out[k] = P_post
    log_norm_out[k] = log_norm


@wp.kernel
def pair_kernel(
    pair_off: wp.array(dtype=i32),
    comp_off: wp.array(dtype=i32),
    det_off: wp.array(dtype=i32),
    w_pred: wp.array(dtype=f64),
    h: wp.array(dtype=vec2d),
    S_inv: wp.array(dtype=mat22d),
    log_norm: wp.array(dtype=f64),
    detections: wp.array(dtype=vec2d),
    gate_threshold: f64,
    detection_probability: f64,
    per_component: int,
    nu_out: wp.array(dtype=vec2d),
    d2_out: wp.array(dtype=f64),
    gate_out: wp.array(dtype=i32),
    q_out: wp.array(dtype=f64),
    numer_out: wp.array(dtype=f64),
):
    """updater.pair_likelihoods for every pair (i, j) of a UE, row-major, plus the numerator
    of eq. (8): nu = [z_d - h_d, wrap(z_theta - h_theta)], d2 = nu^T S_i^-1 nu,
    gate = d2 <= T_G, q = exp(log_norm_i - d2 / 2), numer = P_D w_i q inside the gate, else 0.

    ``per_component`` 0 (the CUDA layout): one thread per pair row t; rows past the last pair
    (capacity) get gate 0. 1 (the CPU layout: Warp's CPU backend runs threads one after
    another): one thread per component i looping over its UE's detections, one owner search
    per component instead of one per pair; rows past the capacity are not written (the step is
    then redone) and rows past the last pair must be zeroed in ``gate_out`` before.
    """
    k = wp.tid()
    i = k  # per component: thread k is component k, rows t0 .. t0 + n with detections d0 ..
    d0 = int(0)
    t0 = int(0)
    n = int(0)
    if per_component == 0:
        if not used(pair_off, k):
            gate_out[k] = 0
            return
        _b, i, d0 = pair_indices(pair_off, comp_off, det_off, k)
        t0 = k
        n = 1
    else:
        if not used(comp_off, k):
            return
        b = owner(comp_off, k)
        d0 = det_off[b]
        n_det = det_off[b + 1] - d0
        t0 = pair_off[b] + (k - comp_off[b]) * n_det
        n = wp.min(n_det, gate_out.shape[0] - t0)
    hz = h[i]
    Si = S_inv[i]
    for m in range(n):
        t = t0 + m
        nu = innovation(detections[d0 + m], hz)
        d2 = mahalanobis2(nu, Si)
        q = wp.exp(log_norm[i] - f64(0.5) * d2)
        nu_out[t] = nu
        d2_out[t] = d2
        q_out[t] = q
        if d2 <= gate_threshold:
            gate_out[t] = 1
            numer_out[t] = detection_probability * w_pred[i] * q
        else:
            gate_out[t] = 0
            numer_out[t] = f64(0.0)


@wp.kernel
def detection_norm_kernel(
    det_off: wp.array(dtype=i32),
    comp_off: wp.array(dtype=i32),
    pair_off: wp.array(dtype=i32),
    numer: wp.array(dtype=f64),
    gate: wp.array(dtype=i32),
    clutter: f64,
    status: wp.array(dtype=i32),
    denom_out: wp.array(dtype=f64),
    gated_out: wp.array(dtype=i32),
):
    """Per detection j: lambda_c + sum_i numer_ij (i in order) and whether any i gated j."""
    j = wp.tid()
    if overflowed(status):
        return
    b = owner(det_off, j)
    n_det = det_off[b + 1] - det_off[b]
    t = pair_off[b] + (j - det_off[b])
    s = f64(0.0)
    g = int(0)
    for _i in range(comp_off[b + 1] - comp_off[b]):
        s = s + numer[t]
        g = g | gate[t]
        t = t + n_det
    denom_out[j] = clutter + s
    gated_out[j] = g


@wp.kernel
def candidate_offsets_kernel(
    comp_off: wp.array(dtype=i32),
    pair_off: wp.array(dtype=i32),
    gate_scan: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    cand_off: wp.array(dtype=i32),
):
    """cand_off[b] = comp_off[b] + (gated pairs of UEs before b); one entry per b in 0..B."""
    b = wp.tid()
    if overflowed(status):
        return
    cand_off[b] = comp_off[b] + gate_scan[pair_off[b]]


@wp.kernel
def missed_kernel(
    comp_off: wp.array(dtype=i32),
    cand_off: wp.array(dtype=i32),
    w_pred: wp.array(dtype=f64),
    m_pred: wp.array(dtype=vec2d),
    P_pred: wp.array(dtype=mat22d),
    types: wp.array(dtype=i32),
    birth_ids: wp.array(dtype=i64),
    miss: f64,
    status: wp.array(dtype=i32),
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    cbid: wp.array(dtype=i64),
):
    """The missed-detection copy (1 - P_D) w_i of component i, first in its UE's posterior."""
    k = wp.tid()
    if overflowed(status) or not used(comp_off, k):
        return
    b = owner(comp_off, k)
    pos = cand_off[b] + (k - comp_off[b])
    cw[pos] = miss * w_pred[k]
    cm[pos] = m_pred[k]
    cP[pos] = P_pred[k]
    ctype[pos] = types[k]
    cbid[pos] = birth_ids[k]


@wp.func
def posterior_mean(m: vec2d, K: mat22d, nu: vec2d) -> vec2d:
    """m + K nu, in updater.py's operation order."""
    return vec2d(
        m[0] + (K[0, 0] * nu[0] + K[0, 1] * nu[1]), m[1] + (K[1, 0] * nu[0] + K[1, 1] * nu[1])
    )


@wp.kernel
def detected_kernel(
    pair_off: wp.array(dtype=i32),
    comp_off: wp.array(dtype=i32),
    det_off: wp.array(dtype=i32),
    cand_off: wp.array(dtype=i32),
    gate: wp.array(dtype=i32),
    gate_scan: wp.array(dtype=i32),
    numer: wp.array(dtype=f64),
    denom: wp.array(dtype=f64),
    nu: wp.array(dtype=vec2d),
    m_pred: wp.array(dtype=vec2d),
    K: wp.array(dtype=mat22d),
    P_post: wp.array(dtype=mat22d),
    types: wp.array(dtype=i32),
    birth_ids: wp.array(dtype=i64),
    status: wp.array(dtype=i32),
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    cbid: wp.array(dtype=i64),
):
    """The EKF posterior of a gated pair (i, j), after the missed copies, row-major.

    w = numer_ij / denom_j, m = m_i + K_i nu_ij, P = P_post_i.
    """
    t = wp.tid()
    if overflowed(status) or gate[t] == 0:
        return
    b, i, j = pair_indices(pair_off, comp_off, det_off, t)
    pos = cand_off[b] + (comp_off[b + 1] - comp_off[b]) + (gate_scan[t] - gate_scan[pair_off[b]])
    cw[pos] = numer[t] / denom[j]
    cm[pos] = posterior_mean(m_pred[i], K[i], nu[t])
    cP[pos] = P_post[i]
    ctype[pos] = types[i]
    cbid[pos] = birth_ids[i]


@wp.kernel
def inverse_kernel(covs: wp.array(dtype=mat22d), inv_out: wp.array(dtype=mat22d)):
    """P^-1 of every component (the merge distance uses the candidate's P_i^-1)."""
    k = wp.tid()
    inv_out[k] = inverse22(covs[k])


@wp.func
def merge_runs(
    cw: wp.array(dtype=f64),
    lo0: int,
    src: wp.array(dtype=i32),
    dst: wp.array(dtype=i32),
    n: int,
    width: int,
):
    """One pass of a bottom-up merge sort: the runs of ``width`` in src[lo0:lo0 + n] (rows
    of cw, each run sorted by weight descending) merged pairwise into dst; ties keep src's
    order (stable)."""
    lo = int(0)
    while lo < n:
        mid = wp.min(lo + width, n)
        hi = wp.min(lo + 2 * width, n)
        a = int(lo)
        c = int(mid)
        for t in range(lo, hi):
            left = a < mid
            if left and c < hi:
                left = not (load(cw, load(src, lo0 + c)) > load(cw, load(src, lo0 + a)))
            if left:
                store(dst, lo0 + t, load(src, lo0 + a))
                a = a + 1
            else:
                store(dst, lo0 + t, load(src, lo0 + c))
                c = c + 1
        lo = hi


@wp.func
def sort_by_weight(
    cw: wp.array(dtype=f64),
    lo: int,
    hi: int,
    threshold: f64,
    order: wp.array(dtype=i32),
    spare: wp.array(dtype=i32),
) -> int:
    """The candidates lo..hi of weight cw[k] >= threshold, stably sorted by weight
    descending into order[lo:lo + n] (the order of :func:`weight_rank`); returns n.

    One thread, O(n log n): a merge sort that alternates between order and spare."""
    n = int(0)
    for k in range(lo, hi):
        if load(cw, k) >= threshold:
            store(order, lo + n, k)
            n = n + 1
    width = int(1)
    in_order = int(1)
    while width < n:
        if in_order == 1:
            merge_runs(cw, lo, order, spare, n, width)
        else:
            merge_runs(cw, lo, spare, order, n, width)
        in_order = 1 - in_order
        width = 2 * width
    if in_order == 0:
        for t in range(n):
            store(order, lo + t, load(spare, lo + t))
    return n


@wp.func
def cap_keep(sw: wp.array(dtype=f64), base: int, nh: int, h: int, max_components: int) -> int:
    """1 when cluster h is among the J_max heaviest of its UE's nh (stable), else 0."""
    rank = int(0)
    if nh > max_components:
        wc = load(sw, base + h)
        for e in range(nh):
            we = load(sw, base + e)
            if we > wc or (we == wc and e < h):
                rank = rank + 1
    return wp.where(rank < max_components, 1, 0)


@wp.kernel
def reduce_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    cbid: wp.array(dtype=i64),
    prune_threshold: f64,
    merge_threshold: f64,
    max_components: int,
    min_kept: int,
    order: wp.array(dtype=i32),
    label: wp.array(dtype=i32),
    head: wp.array(dtype=i32),
    sw: wp.array(dtype=f64),
    sm: wp.array(dtype=vec2d),
    sP: wp.array(dtype=mat22d),
    out_off: wp.array(dtype=i32),
    ow: wp.array(dtype=f64),
    om: wp.array(dtype=vec2d),
    oP: wp.array(dtype=mat22d),
    otype: wp.array(dtype=i32),
    obid: wp.array(dtype=i64),
    out_count: wp.array(dtype=i32),
):
    """reducer.MixtureReducer.reduce for UE b (one thread per UE).

    Prune w < T; stable sort by weight descending; greedy clusters: the heaviest unassigned j
    takes every unassigned i of its type with (m_i - m_j)^T P_i^-1 (m_i - m_j) <= U; a
    cluster is w = sum w_i, m = sum w_i m_i / w, P = sum w_i (P_i + (m - m_i)(m - m_i)^T) / w
    with its head's type and birth id (left as is when no cluster has two members); cap: keep
    the J_max heaviest (stable), in cluster order. Scratch arrays share the candidates' layout.
    Only UEs of more than ``min_kept`` kept candidates are reduced (the others return; -1: all).
    """
    b = wp.tid()
    if overflowed(status):
        return
    base = cand_off[b]
    n = sort_by_weight(cw, base, cand_off[b + 1], prune_threshold, order, label)
    if n <= min_kept:
        return

    for a in range(n):
        label[base + a] = -1
    n_clusters = int(0)
    for a in range(n):
        if label[base + a] >= 0:
            continue
        label[base + a] = n_clusters
        jj = order[base + a]
        head[base + n_clusters] = jj
        mj = cm[jj]
        tj = ctype[jj]
        for c in range(a + 1, n):
            if label[base + c] < 0:
                ii = order[base + c]
                if ctype[ii] == tj:
                    d = cm[ii] - mj
                    Pi = cP_inv[ii]
                    d2 = d[0] * (Pi[0, 0] * d[0] + Pi[0, 1] * d[1]) + d[1] * (
                        Pi[1, 0] * d[0] + Pi[1, 1] * d[1]
                    )
                    if d2 <= merge_threshold:
                        label[base + c] = n_clusters
        n_clusters = n_clusters + 1

    if n_clusters == n:
        for a in range(n):
            ii = order[base + a]
            sw[base + a] = cw[ii]
            sm[base + a] = cm[ii]
            sP[base + a] = cP[ii]
    else:
        for c in range(n_clusters):
            sw[base + c] = f64(0.0)
            sm[base + c] = vec2d(f64(0.0), f64(0.0))
            sP[base + c] = mat22d(f64(0.0), f64(0.0), f64(0.0), f64(0.0))
        for a in range(n):
            c = base + label[base + a]
            ii = order[base + a]
            sw[c] = sw[c] + cw[ii]
            sm[c] = sm[c] + cw[ii] * cm[ii]
        for c in range(n_clusters):
            sm[base + c] = sm[base + c] / sw[base + c]
        for a in range(n):
            c = base + label[base + a]
            ii = order[base + a]
            s = cm[ii] - sm[c]
            sP[c] = sP[c] + cw[ii] * (cP[ii] + wp.outer(s, s))
        for c in range(n_clusters):
            sP[base + c] = sP[base + c] / sw[base + c]

    dst = out_off[b]
    kept = int(0)
    for c in range(n_clusters):
        if cap_keep(sw, base, n_clusters, c, max_components) != 0:
            ow[dst + kept] = sw[base + c]
            om[dst + kept] = sm[base + c]
            oP[dst + kept] = sP[base + c]
            otype[dst + kept] = ctype[head[base + c]]
            obid[dst + kept] = cbid[head[base + c]]
            kept = kept + 1
    out_count[b] = kept


MERGE_WORDS = wp.constant(
    4
)  # bit-set words per row of the parallel merge: UEs of up to 256 kept candidates
MERGE_LIMIT = wp.constant(64 * MERGE_WORDS)
ONE = wp.constant(wp.uint64(1))


@wp.func
def kept_count(cand_off: wp.array(dtype=i32), kept: wp.array(dtype=i32), b: int) -> int:
    """UE b's number of kept candidates (kept[b] is only written for UEs with candidates)."""
    n = int(0)
    if cand_off[b + 1] > cand_off[b]:
        n = kept[b]
    return n


@wp.func
def merge_distance2(d: vec2d, P_inv: mat22d) -> f64:
    """d^T P^-1 d, in reduce_kernel's operation order."""
    return d[0] * (P_inv[0, 0] * d[0] + P_inv[0, 1] * d[1]) + d[1] * (
        P_inv[1, 0] * d[0] + P_inv[1, 1] * d[1]
    )


@wp.func
def bit_set(word: wp.uint64, c: int) -> bool:
    """Whether bit c % 64 of a 64-bit word is set (bit c of a bit set, in its word c // 64)."""
    return ((word >> wp.uint64(c % 64)) & ONE) != wp.uint64(0)


@wp.func
def lowest_bit(word: wp.uint64) -> int:
    """The index of the lowest set bit of a nonzero word (its trailing zeros counted); a loop
    ``while word: c = lowest_bit(word); ...; word = word & (word - ONE)`` visits the set bits
    in ascending order, skipping the clear ones."""
    return wp.bit_count((word & (wp.uint64(0) - word)) - ONE)


@wp.func
def weight_rank(
    cw: wp.array(dtype=f64), lo: int, hi: int, k: int, threshold: f64
) -> tuple[int, int]:
    """(rank of candidate k among the candidates lo..hi of weight >= threshold, heavier or as
    heavy and earlier first; their number): the stable sort by weight descending."""
    wk = load(cw, k)
    rank = int(0)
    n = int(0)
    for e in range(lo, hi):
        we = load(cw, e)
        if we >= threshold:
            n = n + 1
            if we > wk or (we == wk and e < k):
                rank = rank + 1
    return rank, n


@wp.kernel
def prune_rank_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    cw: wp.array(dtype=f64),
    prune_threshold: f64,
    sorted_cand: wp.array(dtype=i32),
    kept: wp.array(dtype=i32),
):
    """Parallel reduce, steps 1-2 (prune, stable sort by weight descending), per candidate k.

    A kept candidate's rank is the number of kept candidates of its UE that precede it
    (heavier, or as heavy and earlier); sorted_cand[base + rank] = k. The UE's first
    candidate writes kept[b].
    """
    k = wp.tid()
    if overflowed(status) or not used(cand_off, k):
        return
    b = owner(cand_off, k)
    base = cand_off[b]
    rank, n = weight_rank(cw, base, cand_off[b + 1], k, prune_threshold)
    if cw[k] >= prune_threshold:
        sorted_cand[base + rank] = k
    if k == base:
        kept[b] = n


@wp.func
def merge_row_word(
    sorted_cand: wp.array(dtype=i32),
    base: int,
    a: int,
    w: int,
    n: int,
    cm: wp.array(dtype=vec2d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    merge_threshold: f64,
    visit: wp.uint64,
) -> wp.uint64:
    """Word w of sorted candidate a's merge row: bit c - 64 w for each later c < n of a's
    type with (m_c - m_a)^T P_c^-1 (m_c - m_a) <= U (sorted positions from ``base``); only
    the candidates whose bit is set in ``visit`` are tested (the others' bits stay 0), in
    order of their set bits."""
    head = load(sorted_cand, base + a)
    mj = load(cm, head)
    tj = load(ctype, head)
    lo = 64 * w
    todo = visit
    if a >= lo + 63 or lo >= n:
        todo = wp.uint64(0)
    elif a >= lo:
        at = ONE << wp.uint64(a - lo)
        todo = todo & ~(at | (at - ONE))  # positions after a
    if n - lo < 64:
        todo = todo & ((ONE << wp.uint64(wp.max(n - lo, 0))) - ONE)  # positions before n
    bits = wp.uint64(0)
    while todo != wp.uint64(0):
        ii = load(sorted_cand, base + lo + lowest_bit(todo))
        if load(ctype, ii) == tj:
            if merge_distance2(load(cm, ii) - mj, load(cP_inv, ii)) <= merge_threshold:
                bits = bits | (todo & (wp.uint64(0) - todo))
        todo = todo & (todo - ONE)
    return bits


@wp.kernel
def merge_rows_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    kept: wp.array(dtype=i32),
    sorted_cand: wp.array(dtype=i32),
    cm: wp.array(dtype=vec2d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    merge_threshold: f64,
    rows: wp.array2d(dtype=wp.uint64),
):
    """Parallel reduce, step 3 (the merge gate), per (sorted position a, word w).

    Bit c - 64 w of rows[base + a, w]: c > a is of a's type and
    (m_c - m_a)^T P_c^-1 (m_c - m_a) <= U (a, c sorted positions of one UE).
    """
    k, w = wp.tid()
    if overflowed(status) or not used(cand_off, k):
        return
    b = owner(cand_off, k)
    base = cand_off[b]
    a = k - base
    n = kept[b]
    if a >= n or n > MERGE_LIMIT:
        return
    rows[k, w] = merge_row_word(
        sorted_cand, base, a, w, n, cm, cP_inv, ctype, merge_threshold, ~wp.uint64(0)
    )


MergeWords = wp.types.vector(length=MERGE_WORDS, dtype=wp.uint64)  # one merge row, in registers


@wp.func
def pick_heads(
    rows: wp.array2d(dtype=wp.uint64),
    base: int,
    n: int,
    n_words: int,
    heads: wp.array(dtype=i32),
) -> int:
    """The greedy cluster heads of a UE's n sorted candidates (merge rows from ``base``), on
    bit sets of n_words words: in weight order, a candidate not absorbed by an earlier head
    is a head; its row less the absorbed set becomes its members (rows overwritten) and
    joins the absorbed set. Writes heads[base + h]; returns their number."""
    absorbed = MergeWords()
    h = int(0)
    # the words' loops are unrolled (static bounds), so that every index of ``absorbed`` is a
    # constant and it stays in registers; the heads of word w are its unabsorbed bits, in order
    for w in range(wp.static(MERGE_WORDS)):
        free = ~absorbed[w]
        while free != wp.uint64(0) and 64 * w < n:
            a = 64 * w + lowest_bit(free)
            if a >= n:
                break
            store(heads, base + h, a)
            h = h + 1
            for v in range(wp.static(MERGE_WORDS)):
                if v < n_words:
                    r = load(rows, base + a, v)
                    store(rows, base + a, v, r & ~absorbed[v])
                    absorbed[v] = absorbed[v] | r
            at = ONE << wp.uint64(a - 64 * w)
            free = ~absorbed[w] & ~(at | (at - ONE))  # the unabsorbed after a
    return h


@wp.func
def greedy_heads(
    sorted_cand: wp.array(dtype=i32),
    base: int,
    n: int,
    n_words: int,
    cm: wp.array(dtype=vec2d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    merge_threshold: f64,
    rows: wp.array2d(dtype=wp.uint64),
    heads: wp.array(dtype=i32),
) -> int:
    """:func:`merge_row_word` and :func:`pick_heads` in one pass, for one thread: the same
    heads and member rows, but the merge gate is evaluated only between a head and the later
    candidates not yet absorbed (O(heads x n) instead of O(n^2) gate tests)."""
    absorbed = MergeWords()
    h = int(0)
    for a in range(n):
        if not bit_set(absorbed[a // 64], a):
            store(heads, base + h, a)
            h = h + 1
            for w in range(n_words):
                bits = merge_row_word(
                    sorted_cand, base, a, w, n, cm, cP_inv, ctype, merge_threshold, ~absorbed[w]
                )
                store(rows, base + a, w, bits)
                absorbed[w] = absorbed[w] | bits
    return h


@wp.kernel
def merge_heads_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    kept: wp.array(dtype=i32),
    max_components: int,
    rows: wp.array2d(dtype=wp.uint64),
    heads: wp.array(dtype=i32),
    n_heads: wp.array(dtype=i32),
    out_count: wp.array(dtype=i32),
):
    """Parallel reduce, step 4 (greedy cluster heads), per UE b, on bit sets.

    In weight order, a candidate not absorbed by an earlier head is a head; its row less
    the absorbed set becomes its members (rows[base + a] is overwritten) and joins the
    absorbed set. UEs of more than MERGE_LIMIT kept candidates get no heads (reduce_kernel
    handles them).
    """
    b = wp.tid()
    if overflowed(status):
        return
    n = kept_count(cand_off, kept, b)
    if n > MERGE_LIMIT:
        n_heads[b] = 0
        return
    h = pick_heads(rows, cand_off[b], n, MERGE_WORDS, heads)
    n_heads[b] = h
    out_count[b] = wp.min(h, max_components)


@wp.func
def cluster_moments(
    rows: wp.array2d(dtype=wp.uint64),
    row: int,
    sorted_cand: wp.array(dtype=i32),
    base: int,
    a: int,
    n: int,
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
) -> tuple[f64, vec2d, mat22d]:
    """The moment-matched cluster of head a (sorted position; its members: bits of
    rows[row]) in weight order, summed as in reduce_kernel: w = sum w_i,
    m = sum w_i m_i / w, P = sum w_i (P_i + (m - m_i)(m - m_i)^T) / w; sorted position c is
    candidate row sorted_cand[base + c] of cw, cm, cP."""
    head = load(sorted_cand, base + a)
    w_head = load(cw, head)
    m_head = load(cm, head)
    w = f64(0.0) + w_head
    m = vec2d(f64(0.0), f64(0.0)) + w_head * m_head
    n_words = (n + 63) // 64  # a member is a later sorted position c < n
    for word in range(a // 64, n_words):
        bits = load(rows, row, word)
        while bits != wp.uint64(0):
            ii = load(sorted_cand, base + 64 * word + lowest_bit(bits))
            wi = load(cw, ii)
            w = w + wi
            m = m + wi * load(cm, ii)
            bits = bits & (bits - ONE)
    m = m / w
    s = m_head - m
    P = mat22d(f64(0.0), f64(0.0), f64(0.0), f64(0.0)) + w_head * (load(cP, head) + wp.outer(s, s))
    for word in range(a // 64, n_words):
        bits = load(rows, row, word)
        while bits != wp.uint64(0):
            ii = load(sorted_cand, base + 64 * word + lowest_bit(bits))
            s = load(cm, ii) - m
            P = P + load(cw, ii) * (load(cP, ii) + wp.outer(s, s))
            bits = bits & (bits - ONE)
    return w, m, P / w


@wp.kernel
def merge_clusters_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    kept: wp.array(dtype=i32),
    n_heads: wp.array(dtype=i32),
    sorted_cand: wp.array(dtype=i32),
    heads: wp.array(dtype=i32),
    rows: wp.array2d(dtype=wp.uint64),
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
    sw: wp.array(dtype=f64),
    sm: wp.array(dtype=vec2d),
    sP: wp.array(dtype=mat22d),
):
    """Parallel reduce, step 5 (moment-matched merge), per cluster h = k - base.

    The head and its members in weight order, summed as in reduce_kernel: w = sum w_i,
    m = sum w_i m_i / w, P = sum w_i (P_i + (m - m_i)(m - m_i)^T) / w; a UE without any
    merge keeps its sorted candidates as they are.
    """
    k = wp.tid()
    if overflowed(status) or not used(cand_off, k):
        return
    b = owner(cand_off, k)
    base = cand_off[b]
    nh = n_heads[b]
    if k - base >= nh:
        return
    a = heads[k]
    if nh == kept[b]:
        ii = sorted_cand[base + a]
        sw[k] = cw[ii]
        sm[k] = cm[ii]
        sP[k] = cP[ii]
        return
    w, m, P = cluster_moments(rows, base + a, sorted_cand, base, a, kept[b], cw, cm, cP)
    sw[k] = w
    sm[k] = m
    sP[k] = P


@wp.kernel
def cap_keep_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    n_heads: wp.array(dtype=i32),
    sw: wp.array(dtype=f64),
    max_components: int,
    keep: wp.array(dtype=i32),
):
    """Parallel reduce, step 6a (cap), per cluster: kept when fewer than J_max clusters of
    its UE are heavier (or as heavy and earlier)."""
    k = wp.tid()
    if overflowed(status) or not used(cand_off, k):
        return
    b = owner(cand_off, k)
    base = cand_off[b]
    nh = n_heads[b]
    h = k - base
    if h >= nh:
        return
    keep[k] = cap_keep(sw, base, nh, h, max_components)


@wp.kernel
def cap_write_kernel(
    cand_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    n_heads: wp.array(dtype=i32),
    keep: wp.array(dtype=i32),
    sorted_cand: wp.array(dtype=i32),
    heads: wp.array(dtype=i32),
    sw: wp.array(dtype=f64),
    sm: wp.array(dtype=vec2d),
    sP: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    cbid: wp.array(dtype=i64),
    out_off: wp.array(dtype=i32),
    ow: wp.array(dtype=f64),
    om: wp.array(dtype=vec2d),
    oP: wp.array(dtype=mat22d),
    otype: wp.array(dtype=i32),
    obid: wp.array(dtype=i64),
):
    """Parallel reduce, step 6b (cap), per kept cluster: written after the kept clusters
    before it, with its head's type and birth id."""
    k = wp.tid()
    if overflowed(status) or not used(cand_off, k):
        return
    b = owner(cand_off, k)
    base = cand_off[b]
    h = k - base
    if h >= n_heads[b] or keep[k] == 0:
        return
    dst = out_off[b]
    for e in range(h):
        dst = dst + keep[base + e]
    first = sorted_cand[base + heads[k]]
    ow[dst] = sw[k]
    om[dst] = sm[k]
    oP[dst] = sP[k]
    otype[dst] = ctype[first]
    obid[dst] = cbid[first]


@wp.func
def birth_component(z: vec2d, ue: vec2d, noise: mat22d) -> tuple[vec2d, mat22d]:
    """birth.MeasurementDrivenBirth's component of detection z = [d, theta] seen from ue:
    m = ue + d [cos theta, sin theta], P = G Sigma G^T with G = [[c, -d s], [s, d c]]."""
    c = wp.cos(z[1])
    s = wp.sin(z[1])
    G = mat22d(c, -z[0] * s, s, z[0] * c)
    return vec2d(ue[0] + z[0] * c, ue[1] + z[0] * s), (G @ noise) @ wp.transpose(G)


@wp.kernel
def births_kernel(
    det_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    detections: wp.array(dtype=vec2d),
    det_gated: wp.array(dtype=i32),
    ue: wp.array(dtype=vec2d),
    noise: mat22d,
    birth_weight: f64,
    out_off: wp.array(dtype=i32),
    post_count: wp.array(dtype=i32),
    next_birth_id: wp.array(dtype=i64),
    ow: wp.array(dtype=f64),
    om: wp.array(dtype=vec2d),
    oP: wp.array(dtype=mat22d),
    otype: wp.array(dtype=i32),
    obid: wp.array(dtype=i64),
    out_count: wp.array(dtype=i32),
    birth_count: wp.array(dtype=i32),
):
    """birth.MeasurementDrivenBirth for the ungated detections of UE b, after its posterior.

    m = ue + d [cos theta, sin theta], P = G Sigma G^T with G = [[c, -d s], [s, d c]],
    weight P_B; scatterers of all ungated detections, then reflectors; ids consecutive in
    detection order from next_birth_id[b], which advances by their number.
    """
    b = wp.tid()
    if overflowed(status):
        return
    first = det_off[b]
    n_det = det_off[b + 1] - first
    n_birth = int(0)
    for j in range(n_det):
        if det_gated[first + j] == 0:
            n_birth = n_birth + 1
    dst = out_off[b] + post_count[b]
    u = ue[b]
    bid0 = next_birth_id[b]
    k = int(0)
    for j in range(n_det):
        if det_gated[first + j] != 0:
            continue
        m, P = birth_component(detections[first + j], u, noise)
        for blk in range(2):
            q = dst + blk * n_birth + k
            ow[q] = birth_weight
            om[q] = m
            oP[q] = P
            otype[q] = blk
            obid[q] = bid0 + wp.int64(k)
        k = k + 1
    next_birth_id[b] = bid0 + wp.int64(n_birth)
    birth_count[b] = n_birth
    out_count[b] = post_count[b] + 2 * n_birth


@wp.func
def advance_ue(
    b: int,
    ue: wp.array(dtype=vec2d),
    ue_prev: wp.array(dtype=vec2d),
    has_prev: wp.array(dtype=i32),
    steps: wp.array(dtype=i64),
):
    """UE b after its step: ue_prev = ue, steps += 1."""
    ue_prev[b] = ue[b]
    has_prev[b] = 1
    steps[b] = steps[b] + wp.int64(1)


@wp.kernel
def advance_ue_kernel(
    ue: wp.array(dtype=vec2d),
    ue_prev: wp.array(dtype=vec2d),
    has_prev: wp.array(dtype=i32),
    steps: wp.array(dtype=i64),
    status: wp.array(dtype=i32),
):
    """ue_prev = ue, steps += 1 for every UE."""
    b = wp.tid()
    if overflowed(status):
        return
    advance_ue(b, ue, ue_prev, has_prev, steps)


@wp.kernel
def compact_kernel(
    new_off: wp.array(dtype=i32),
    src_off: wp.array(dtype=i32),
    status: wp.array(dtype=i32),
    sw: wp.array(dtype=f64),
    sm: wp.array(dtype=vec2d),
    sP: wp.array(dtype=mat22d),
    stype: wp.array(dtype=i32),
    sbid: wp.array(dtype=i64),
    w: wp.array(dtype=f64),
    m: wp.array(dtype=vec2d),
    P: wp.array(dtype=mat22d),
    types: wp.array(dtype=i32),
    bids: wp.array(dtype=i64),
):
    """Gather UE b's components from its padded slot src_off[b] to new_off[b] (no gaps)."""
    k = wp.tid()
    if overflowed(status) or not used(new_off, k):
        return
    b = owner(new_off, k)
    s = src_off[b] + (k - new_off[b])
    w[k] = sw[s]
    m[k] = sm[s]
    P[k] = sP[s]
    types[k] = stype[s]
    bids[k] = sbid[s]


@wp.kernel
def pair_counts_kernel(
    comp_off: wp.array(dtype=i32),
    det_off: wp.array(dtype=i32),
    counts: wp.array(dtype=i32),
):
    """J_b M_b."""
    b = wp.tid()
    counts[b] = (comp_off[b + 1] - comp_off[b]) * (det_off[b + 1] - det_off[b])


@wp.kernel
def slot_kernel(det_off: wp.array(dtype=i32), max_components: int, slot: wp.array(dtype=i32)):
    """Padded output slot of UE b: b J_max + 2 (detections before b), for b in 0..B."""
    b = wp.tid()
    slot[b] = b * max_components + 2 * det_off[b]


@wp.kernel
def capacity_kernel(
    offsets: wp.array(dtype=i32), capacity: int, entry: int, status: wp.array(dtype=i32)
):
    """status[entry] = offsets[-1] (rows needed); status[0] = 1 when that exceeds capacity."""
    if overflowed(status):
        return
    total = offsets[offsets.shape[0] - 1]
    status[entry] = total
    if total > capacity:
        status[0] = 1
