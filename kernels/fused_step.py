# ruff: noqa: UP018, RUF046  (Warp needs int(0) to declare a variable mutated in a dynamic loop)
"""The whole EK-PHD step of a UE in one block: one launch for a ragged batch of UEs (float64).

``fused_step_kernel`` is launched tiled, one block per UE b; the block's lanes share the
stages of :mod:`radarmap.kernels.phd_kernels` (same operation order, so the results equal the
multi-launch step and the numpy stepper to rounding) and meet at a barrier between stages:

1. lanes over components i: prediction, update terms, gate bits g_ij = d2_ij <= T_G;
2. lanes over detections j: denominator lambda_c + sum_i P_D w_i q_ij (gated i, in order);
3. lanes over components: the missed copy, then the posterior of each gated pair (row-major);
4. lanes over candidates: prune and rank by weight (stable, descending);
5. lanes over (candidate, 64-bit word): the merge-gate bit rows; one lane picks the heads;
6. lanes over clusters: moment matching, the cap, the write to UE b's padded output slot;
7. lanes over detections: births of the ungated detections after the posterior.

Only the gated pairs' likelihoods are evaluated (a pair outside the gate adds an exact 0 to
the denominator) and nothing per pair is stored but one gate bit, so a step reads its inputs,
writes its outputs and keeps its candidates in per-UE scratch slots of ``CAND_SLOT`` rows.
A UE with more candidates than a slot holds, or with more than ``MAX_DETECTIONS``
detections, sets ``status[0]`` and writes nothing; the caller then runs the multi-launch
step (see batch.DeviceMixtureBatch).
The block's per-UE state changes (UE position, birth ids, step count) are committed by
``commit_kernel`` after the output is compacted, only when no UE overflowed.
"""

import warp as wp

from radarmap.kernels.phd_kernels import (
    MERGE_WORDS,
    ONE,
    MergeWords,
    advance_ue,
    birth_component,
    bit_set,
    cap_keep,
    cluster_moments,
    f64,
    i32,
    i64,
    innovation,
    inverse22,
    mahalanobis2,
    mat22d,
    merge_distance2,
    overflowed,
    posterior_mean,
    predict_component,
    sort_by_weight,
    update_terms,
    vec2d,
)

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

CAND_SLOT = wp.constant(64 * MERGE_WORDS)  # candidates per UE (the parallel merge's limit)
_GATE_WORDS = 2
GATE_WORDS = wp.constant(_GATE_WORDS)  # 64-bit gate words per component
MAX_DETECTIONS = wp.constant(64 * _GATE_WORDS)  # per UE: one gate bit per detection
BLOCK_DIM_CUDA = 64  # lanes per UE on CUDA: 64 beat 32 and 128 on the H100 (bench_filter_step)


@wp.func_native("WP_TILE_SYNC();")
def barrier(): ...


@wp.kernel
def fused_step_kernel(
    comp_off: wp.array(dtype=i32),
    weights: wp.array(dtype=f64),
    means: wp.array(dtype=vec2d),
    covs: wp.array(dtype=mat22d),
    types: wp.array(dtype=i32),
    birth_ids: wp.array(dtype=i64),
    ue_prev: wp.array(dtype=vec2d),
    has_prev: wp.array(dtype=i32),
    ue: wp.array(dtype=vec2d),
    det_off: wp.array(dtype=i32),
    detections: wp.array(dtype=vec2d),
    next_birth_id: wp.array(dtype=i64),
    noise: mat22d,
    survival: f64,
    exact: i32,
    gate_threshold: f64,
    detection_probability: f64,
    clutter: f64,
    prune_threshold: f64,
    merge_threshold: f64,
    max_components: int,
    birth_weight: f64,
    cand_slot: int,
    # per-component scratch (comp_off layout)
    w_pred: wp.array(dtype=f64),
    h_pred: wp.array(dtype=vec2d),
    S_inv: wp.array(dtype=mat22d),
    log_norm: wp.array(dtype=f64),
    gate_bits: wp.array2d(dtype=wp.uint64),
    gate_count: wp.array(dtype=i32),
    # per-detection scratch (det_off layout)
    denom: wp.array(dtype=f64),
    # per-UE candidate slots: rows b * cand_slot ... (b + 1) * cand_slot
    cw: wp.array(dtype=f64),
    cm: wp.array(dtype=vec2d),
    cP: wp.array(dtype=mat22d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    cbid: wp.array(dtype=i64),
    sw: wp.array(dtype=f64),
    sm: wp.array(dtype=vec2d),
    sP: wp.array(dtype=mat22d),
    keep: wp.array(dtype=i32),
    sorted_cand: wp.array(dtype=i32),
    members: wp.array2d(dtype=wp.uint64),
    heads: wp.array(dtype=i32),
    # per-UE scratch
    n_heads: wp.array(dtype=i32),
    # outputs: [overflow, largest candidate count], per detection, UE b's padded slot, per UE
    status: wp.array(dtype=i32),
    det_gated: wp.array(dtype=i32),
    ow: wp.array(dtype=f64),
    om: wp.array(dtype=vec2d),
    oP: wp.array(dtype=mat22d),
    otype: wp.array(dtype=i32),
    obid: wp.array(dtype=i64),
    post_count: wp.array(dtype=i32),
    birth_count: wp.array(dtype=i32),
    total_count: wp.array(dtype=i32),
    next_birth_out: wp.array(dtype=i64),
):
    """One EK-PHD step of UE b (the stages of the module docstring). Every lane reaches every
    barrier: a lane with nothing to do in a stage skips its loop, none returns early."""
    b, lane = wp.tid()
    lanes = wp.block_dim()
    c0 = comp_off[b]
    J = comp_off[b + 1] - c0
    d0 = det_off[b]
    M = det_off[b + 1] - d0
    now = ue[b]
    prev = now
    if has_prev[b] != 0:
        prev = ue_prev[b]
    base = b * cand_slot
    slot = b * max_components + 2 * d0  # phd_kernels.slot_kernel
    fits = M <= MAX_DETECTIONS

    # 1. per component: prediction, update terms and gate bits (phd_kernels.pair_kernel)
    if fits:
        for i in range(lane, J, lanes):
            k = c0 + i
            m, P = predict_component(means[k], covs[k], types[k], prev, now, exact)
            h, _S, Si, _K, _P_post, ln = update_terms(m, P, now, noise)
            w_pred[k] = survival * weights[k]
            h_pred[k] = h
            S_inv[k] = Si
            log_norm[k] = ln
            n_gated = int(0)
            for w in range(GATE_WORDS):
                bits = wp.uint64(0)
                for j in range(64 * w, wp.min(64 * w + 64, M)):
                    if mahalanobis2(innovation(detections[d0 + j], h), Si) <= gate_threshold:
                        bits = bits | (ONE << wp.uint64(j - 64 * w))
                        n_gated = n_gated + 1
                gate_bits[k, w] = bits
            gate_count[k] = n_gated
    barrier()
    # shared copies of the gate bits and counts (components past J are never read; the tiles
    # are only read, see below)
    s_gate = wp.tile_load(
        gate_bits, shape=(CAND_SLOT, GATE_WORDS), offset=(c0, 0), storage="shared"
    )
    s_count = wp.tile_load(gate_count, shape=CAND_SLOT, offset=c0, storage="shared")

    n_cand = J
    if fits and J <= CAND_SLOT:
        for i in range(J):
            n_cand = n_cand + s_count[i]
    ok = fits and n_cand <= cand_slot
    if lane == 0:
        wp.atomic_max(status, 1, n_cand)
        if not ok:
            status[0] = 1

    # 2. per detection: lambda_c + sum_i P_D w_i q_ij over the gated i (detection_norm_kernel)
    if ok:
        for j in range(lane, M, lanes):
            z = detections[d0 + j]
            s = f64(0.0)
            g = int(0)
            for i in range(J):
                k = c0 + i
                if bit_set(s_gate[i, j // 64], j):
                    d2 = mahalanobis2(innovation(z, h_pred[k]), S_inv[k])
                    s = s + detection_probability * w_pred[k] * wp.exp(log_norm[k] - f64(0.5) * d2)
                    g = 1
            denom[d0 + j] = clutter + s
            det_gated[d0 + j] = g
    barrier()
    s_gated = wp.tile_load(det_gated, shape=MAX_DETECTIONS, offset=d0, storage="shared")

    # 3. per component: the missed copy, then the gated pairs' posteriors (missed_kernel,
    # detected_kernel); the terms are recomputed rather than stored
    if ok:
        for i in range(lane, J, lanes):
            k = c0 + i
            m, P = predict_component(means[k], covs[k], types[k], prev, now, exact)
            wi = w_pred[k]
            pos = base + i
            cw[pos] = (f64(1.0) - detection_probability) * wi
            cm[pos] = m
            cP[pos] = P
            cP_inv[pos] = inverse22(P)
            ctype[pos] = types[k]
            cbid[pos] = birth_ids[k]
            if s_count[i] == 0:
                continue
            h, _S, Si, Kg, P_post, ln = update_terms(m, P, now, noise)
            pos = base + J
            for e in range(i):
                pos = pos + s_count[e]
            P_post_inv = inverse22(P_post)
            for j in range(M):
                if bit_set(s_gate[i, j // 64], j):
                    nu = innovation(detections[d0 + j], h)
                    q = wp.exp(ln - f64(0.5) * mahalanobis2(nu, Si))
                    cw[pos] = detection_probability * wi * q / denom[d0 + j]
                    cm[pos] = posterior_mean(m, Kg, nu)
                    cP[pos] = P_post
                    cP_inv[pos] = P_post_inv
                    ctype[pos] = types[k]
                    cbid[pos] = birth_ids[k]
                    pos = pos + 1
    barrier()

    # Shared copies of what the reduction reads most (candidate k of UE b is row k; rows past
    # its candidates hold the next slot or zeros and are never read). They are only read: a
    # shared tile written in a lane's loop or passed to a @wp.func put the lanes out of step
    # (seen on Warp 1.19's CPU fibers; tile_shared_t's copy assignment in native/tile.h has a
    # barrier, which lanes then reach a different number of times). So the loops over the
    # tiles are written out here instead of calling phd_kernels' weight_rank, merge_row_word
    # and pick_heads (same operation order), and what a stage writes goes to global scratch,
    # copied to a shared tile after it.
    s_w = wp.tile_load(cw, shape=CAND_SLOT, offset=base, storage="shared")
    s_m = wp.tile_load(cm, shape=CAND_SLOT, offset=base, storage="shared")
    s_P_inv = wp.tile_load(cP_inv, shape=CAND_SLOT, offset=base, storage="shared")
    s_type = wp.tile_load(ctype, shape=CAND_SLOT, offset=base, storage="shared")

    # 4. per candidate: prune, stable rank by weight descending (prune_rank_kernel); one
    # lane (the CPU) sorts instead: O(n log n) rather than n ranks of O(n) each
    n = int(0)
    if ok and lanes == 1:
        n = sort_by_weight(cw, base, n_cand, prune_threshold, sorted_cand, heads)
    elif ok:
        for e in range(n_cand):
            if s_w[e] >= prune_threshold:
                n = n + 1
        for k in range(lane, n_cand, lanes):
            wk = s_w[k]
            if wk >= prune_threshold:
                rank = int(0)
                for e in range(n_cand):
                    we = s_w[e]
                    if we >= prune_threshold and (we > wk or (we == wk and e < k)):
                        rank = rank + 1
                sorted_cand[base + rank] = k
    barrier()
    s_sorted = wp.tile_load(sorted_cand, shape=CAND_SLOT, offset=base, storage="shared")

    # 5. merge-gate bit rows per (sorted position, word) (merge_rows_kernel), then the heads
    # (merge_heads_kernel) by one lane, into the global members rows and heads
    n_words = (n + 63) // 64  # words past the last candidate stay unread
    if ok:
        for t in range(lane, n * n_words, lanes):
            a = t // n_words
            lo = 64 * (t % n_words)
            head = s_sorted[a]
            mj = s_m[head]
            tj = s_type[head]
            bits = wp.uint64(0)
            for c in range(wp.max(lo, a + 1), wp.min(lo + 64, n)):
                ii = s_sorted[c]
                if s_type[ii] == tj:
                    if merge_distance2(s_m[ii] - mj, s_P_inv[ii]) <= merge_threshold:
                        bits = bits | (ONE << wp.uint64(c - lo))
            members[base + a, t % n_words] = bits
    barrier()
    s_rows = wp.tile_load(
        members, shape=(CAND_SLOT, MERGE_WORDS), offset=(base, 0), storage="shared"
    )
    if ok and lane == 0:
        absorbed = MergeWords()
        n_h = int(0)
        for a in range(n):
            if not bit_set(absorbed[a // 64], a):
                heads[base + n_h] = a
                for w in range(n_words):
                    r = s_rows[a, w]
                    members[base + a, w] = r & ~absorbed[w]
                    absorbed[w] = absorbed[w] | r
                n_h = n_h + 1
        n_heads[b] = n_h
    barrier()

    # 6. per cluster: moment matching (merge_clusters_kernel), the cap, the write
    nh = int(0)
    if ok:
        nh = n_heads[b]
        for hc in range(lane, nh, lanes):
            a = heads[base + hc]
            if nh == n:
                ii = base + sorted_cand[base + a]
                sw[base + hc] = cw[ii]
                sm[base + hc] = cm[ii]
                sP[base + hc] = cP[ii]
            else:
                wsum, mu, P = cluster_moments(
                    members, base + a, sorted_cand, base, a, n, base, cw, cm, cP
                )
                sw[base + hc] = wsum
                sm[base + hc] = mu
                sP[base + hc] = P
    barrier()
    if ok:  # cap_keep_kernel
        for hc in range(lane, nh, lanes):
            keep[base + hc] = cap_keep(sw, base, nh, hc, max_components)
    barrier()
    s_keep = wp.tile_load(keep, shape=CAND_SLOT, offset=base, storage="shared")
    post = wp.min(nh, max_components)
    if ok:  # cap_write_kernel
        for hc in range(lane, nh, lanes):
            if s_keep[hc] != 0:
                dst = slot
                for e in range(hc):
                    dst = dst + s_keep[e]
                first = base + sorted_cand[base + heads[base + hc]]
                ow[dst] = sw[base + hc]
                om[dst] = sm[base + hc]
                oP[dst] = sP[base + hc]
                otype[dst] = ctype[first]
                obid[dst] = cbid[first]

        # 7. per detection: births of the ungated ones after the posterior (births_kernel)
        n_birth = int(0)
        for j in range(M):
            if s_gated[j] == 0:
                n_birth = n_birth + 1
        bid0 = next_birth_id[b]
        for j in range(lane, M, lanes):
            if s_gated[j] == 0:
                rank = int(0)
                for e in range(j):
                    if s_gated[e] == 0:
                        rank = rank + 1
                m, P = birth_component(detections[d0 + j], now, noise)
                for blk in range(2):
                    dst_b = slot + post + blk * n_birth + rank
                    ow[dst_b] = birth_weight
                    om[dst_b] = m
                    oP[dst_b] = P
                    otype[dst_b] = blk
                    obid[dst_b] = bid0 + wp.int64(rank)
        if lane == 0:
            post_count[b] = post
            birth_count[b] = n_birth
            total_count[b] = post + 2 * n_birth
            next_birth_out[b] = bid0 + wp.int64(n_birth)


@wp.kernel
def commit_kernel(
    ue: wp.array(dtype=vec2d),
    next_birth_out: wp.array(dtype=i64),
    status: wp.array(dtype=i32),
    ue_prev: wp.array(dtype=vec2d),
    has_prev: wp.array(dtype=i32),
    next_birth_id: wp.array(dtype=i64),
    steps: wp.array(dtype=i64),
):
    """After a fused step that did not overflow: phd_kernels.advance_ue, birth ids advanced."""
    b = wp.tid()
    if overflowed(status):
        return
    advance_ue(b, ue, ue_prev, has_prev, steps)
    next_birth_id[b] = next_birth_out[b]
