# ruff: noqa: UP018, RUF046, F811  (Warp needs int(0) to declare a variable mutated in a dynamic loop; lane_shuffle is a Warp overload, one per dtype)
"""The whole EK-PHD step of a UE in one block: one launch for a ragged batch of UEs (float64).

``fused_step_kernel`` (several lanes, CUDA) and ``fused_step_kernel_one_lane`` (block_dim 1,
the CPU; :func:`_make_fused_step_kernel`) are launched tiled, one block per UE b; the lanes
share the stages of :mod:`radarmap.kernels.phd_kernels` (same operation order, so the results
equal the multi-launch step and the numpy stepper to rounding) and meet at a barrier between
stages:

1. lanes over components i: prediction, update terms, gate bits g_ij = d2_ij <= T_G;
2. lanes over components: each gated pair's mass P_D w_i q_ij into its candidate row
   (row-major); then lanes over detections j: the denominator lambda_c + the sum of j's
   masses (gated i, in order);
3. lanes over components: the missed copy, then the posterior of each gated pair;
4. lanes over candidates: prune and rank by weight (stable, descending; one lane sorts); up
   to MERGE_CHUNKS x lanes candidates, from the lanes' registers (lane_weight_ranks);
5. the greedy merge: up to MERGE_CHUNKS x lanes candidates from the lanes' registers, a head
   at a time (lane_greedy_heads: a shuffle and one vote per chunk); more, lanes over
   (candidate, 64-bit word): the merge-gate bit rows (tested against the candidates of its
   own type only), then one lane picks the heads; one lane alone (the CPU) does both in one
   greedy pass, gating a head only against the unabsorbed;
6. lanes over clusters: moment matching, the cap, the write to UE b's padded output slot;
7. lanes over detections: births of the ungated detections after the posterior.

Only the gated pairs' likelihoods are evaluated, once each (a pair outside the gate adds an
exact 0 to the denominator), and nothing per pair is stored but a gate bit and the gated
pairs' masses in their candidate rows, so a step reads its inputs, writes its outputs and
keeps its candidates in per-UE scratch slots of ``CAND_SLOT`` rows. Array elements are read
and written unchecked (phd_kernels.load and store): Warp's checked indexing was a third of
the kernel's instructions.
What a stage writes for the next stays in global scratch, read after a barrier (which makes
it visible to the block's lanes): shared-memory tiles of it (~31 KB per block) limited an
H100 to 6-7 blocks per SM and made the kernel slower (ncu, bench/RESULTS.md), and on the CPU
their copies cost ~8 us per UE.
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
    REFLECTOR,
    MergeWords,
    advance_ue,
    birth_component,
    cap_keep,
    cluster_moments,
    f64,
    greedy_heads,
    i32,
    i64,
    innovation,
    inverse22,
    load,
    lowest_bit,
    mahalanobis2,
    mat22d,
    merge_distance2,
    merge_row_word,
    overflowed,
    pick_heads,
    posterior_mean,
    predict_component,
    sort_by_weight,
    store,
    update_terms,
    vec2d,
    weight_rank,
)

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

CAND_SLOT = wp.constant(64 * MERGE_WORDS)  # candidates per UE (the parallel merge's limit)
_GATE_WORDS = 2
GATE_WORDS = wp.constant(_GATE_WORDS)  # 64-bit gate words per component
MAX_DETECTIONS = wp.constant(64 * _GATE_WORDS)  # per UE: one gate bit per detection
GATE_SCREEN_MARGIN = wp.constant(wp.float64(1.0 + 1e-6))  # see stage 1
BLOCK_DIM_CUDA = 32  # lanes per UE on CUDA: best of 32-256 on an H100 without tiles (dc87a5b)
LANE_COUNTS = (1, 2, 4, 8, 16, 32)  # one warp's (the votes), dividing a 64-bit merge word
MERGE_CHUNKS = wp.constant(3)  # sorted candidates per lane in lane_greedy_heads' registers
# Registers per thread of the several-lane kernel (__maxnreg__): the lanes' candidates of
# stages 4-5 need more than the 72 that suited the kernel before them (0.531 against 0.506 ms
# at 128 for B = 10 000 on an H100, bench/RESULTS.md session 25); bench_filter_step sweeps it
CUDA_MAX_REGISTERS = 128


def check_block_dim(block_dim: int) -> None:
    """Refuse a number of lanes per UE that the fused kernels cannot run (LANE_COUNTS)."""
    if block_dim not in LANE_COUNTS:
        raise ValueError(f"block_dim: the fused step runs {LANE_COUNTS} lanes, got {block_dim}")


@wp.func_native("WP_TILE_SYNC();")
def barrier(): ...


# Votes and shuffles of the block's lanes (one warp: at most 32, every one of which must reach
# the call). On the CPU, where the lanes are fibers of one thread taking turns at barriers
# (warp.config.enable_cpu_blocks), they pass through a static array: CPU launches of the fused
# kernel are serialised (batch._cpu_tile_launch). The first barrier keeps a fast fiber from
# overwriting a value that a slow one has yet to read.
_LANE_MASK = "blockDim.x >= 32 ? 0xffffffffu : (1u << blockDim.x) - 1u"
_CPU_EXCHANGE = """
static {type} values[32];
WP_TILE_SYNC();
values[WP_TILE_THREAD_IDX] = {value};
WP_TILE_SYNC();
"""


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
return __ballot_sync({_LANE_MASK}, pred);
#else
{_CPU_EXCHANGE.format(type="int", value="pred")}
unsigned int mask = 0;
for (int l = 0; l < WP_TILE_BLOCK_DIM; ++l)
    mask |= (unsigned int)(values[l] != 0) << l;
return mask;
#endif
""")
def lane_ballot(pred: int) -> wp.uint32:
    """Bit l: lane l's ``pred != 0`` (__ballot_sync)."""
    ...


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
int hi = __shfl_sync({_LANE_MASK}, __double2hiint(v), src);
int lo = __shfl_sync({_LANE_MASK}, __double2loint(v), src);
return __hiloint2double(hi, lo);
#else
{_CPU_EXCHANGE.format(type="double", value="v")}
return values[src];
#endif
""")
def lane_shuffle(v: f64, src: int) -> f64:
    """Lane ``src``'s ``v`` (__shfl_sync)."""
    ...


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
return __shfl_sync({_LANE_MASK}, v, src);
#else
{_CPU_EXCHANGE.format(type="int", value="v")}
return values[src];
#endif
""")
def lane_shuffle(v: int, src: int) -> int:
    """Lane ``src``'s ``v`` (__shfl_sync)."""
    ...


@wp.func
def lowest_bit32(word: wp.uint32) -> int:
    """The index of the lowest set bit of a nonzero 32-bit word."""
    return wp.bit_count((word & (wp.uint32(0) - word)) - wp.uint32(1))


ChunkF = wp.types.vector(length=MERGE_CHUNKS, dtype=f64)
ChunkI = wp.types.vector(length=MERGE_CHUNKS, dtype=i32)
ChunkU = wp.types.vector(length=MERGE_CHUNKS, dtype=wp.uint32)


@wp.func
def lane_weight_ranks(
    cw: wp.array(dtype=f64),
    base: int,
    n_cand: int,
    prune_threshold: f64,
    sorted_cand: wp.array(dtype=i32),
    lane: int,
    lanes: int,
) -> int:
    """Stage 4 (prune_rank_kernel's stable sort by weight, descending) by the ``lanes`` lanes
    of one warp for n_cand <= MERGE_CHUNKS x lanes candidate rows from ``base``, each lane
    returning the number kept (w >= the prune threshold). Lane l keeps the weights of rows
    s lanes + l in registers; each kept weight in turn is shuffled to all, and each lane
    counts, for its rows, the kept ones heavier or as heavy and earlier (weight_rank): its
    rank, at which it writes sorted_cand. Every lane must call it."""
    w = ChunkF()
    rank = ChunkI()
    n = int(0)
    for s in range(wp.static(MERGE_CHUNKS)):
        kept = int(0)
        if s * lanes + lane < n_cand:
            w[s] = load(cw, base + s * lanes + lane)
            if w[s] >= prune_threshold:
                kept = 1
        n = n + wp.bit_count(lane_ballot(kept))
    for s_e in range(wp.static(MERGE_CHUNKS)):
        for l_e in range(wp.min(lanes, n_cand - s_e * lanes)):
            e = s_e * lanes + l_e
            w_e = lane_shuffle(w[s_e], l_e)
            if w_e >= prune_threshold:  # the same for every lane
                for s in range(wp.static(MERGE_CHUNKS)):
                    if w_e > w[s] or (w_e == w[s] and e < s * lanes + lane):
                        rank[s] = rank[s] + 1
    for s in range(wp.static(MERGE_CHUNKS)):
        c = s * lanes + lane
        if c < n_cand and w[s] >= prune_threshold:
            store(sorted_cand, base + rank[s], base + c)
    return n


@wp.func
def lane_greedy_heads(
    sorted_cand: wp.array(dtype=i32),
    base: int,
    n: int,
    cm: wp.array(dtype=vec2d),
    cP_inv: wp.array(dtype=mat22d),
    ctype: wp.array(dtype=i32),
    merge_threshold: f64,
    rows: wp.array2d(dtype=wp.uint64),
    heads: wp.array(dtype=i32),
    lane: int,
    lanes: int,
) -> int:
    """phd_kernels.greedy_heads by the ``lanes`` lanes of one warp for n <= MERGE_CHUNKS x
    lanes sorted candidates, each lane returning the number of heads. Lane l keeps sorted
    positions s lanes + l (chunk s) in registers: mean, inverse covariance, type. Every lane
    holds the unabsorbed set, a 32-bit word per chunk. The head a is its lowest position; its
    lane shuffles a's mean and type to all, each lane tests its unabsorbed positions of a's
    type, (m_c - m_a)^T P_c^-1 (m_c - m_a) <= U, and a vote per chunk gives a's members.
    Lane 0 writes heads[base + h] and a's member row (64-bit words over sorted positions).

    So a head costs a shuffle, one gate test per lane and chunk, and a vote: nothing is read
    from memory inside the greedy loop, which the merge rows' dependent loads made
    latency-bound (bench/RESULTS.md, session 25). Every lane must call it."""
    mx = ChunkF()
    my = ChunkF()
    p00 = ChunkF()
    p01 = ChunkF()
    p10 = ChunkF()
    p11 = ChunkF()
    tc = ChunkI()
    free = ChunkU()
    for s in range(wp.static(MERGE_CHUNKS)):
        c = s * lanes + lane
        valid = int(0)
        if c < n:
            ii = load(sorted_cand, base + c)
            m = load(cm, ii)
            Pi = load(cP_inv, ii)
            mx[s] = m[0]
            my[s] = m[1]
            p00[s] = Pi[0, 0]
            p01[s] = Pi[0, 1]
            p10[s] = Pi[1, 0]
            p11[s] = Pi[1, 1]
            tc[s] = load(ctype, ii)
            valid = 1
        free[s] = lane_ballot(valid)
    h = int(0)
    while True:
        s_a = int(-1)  # the lowest unabsorbed position: chunk s_a, lane l_a
        l_a = int(0)
        for s in range(wp.static(MERGE_CHUNKS - 1), -1, -1):
            if free[s] != wp.uint32(0):
                s_a = s
                l_a = lowest_bit32(free[s])
        if s_a < 0:
            break
        hx = f64(0.0)
        hy = f64(0.0)
        ht = int(0)
        for s in range(wp.static(MERGE_CHUNKS)):
            if s == s_a:
                hx = mx[s]
                hy = my[s]
                ht = tc[s]
                free[s] = free[s] & ~(wp.uint32(1) << wp.uint32(l_a))
        hx = lane_shuffle(hx, l_a)
        hy = lane_shuffle(hy, l_a)
        ht = lane_shuffle(ht, l_a)
        a = s_a * lanes + l_a
        row = MergeWords()
        for s in range(wp.static(MERGE_CHUNKS)):
            if free[s] != wp.uint32(0):  # the same for every lane, so all of them vote
                hit = int(0)
                if ((free[s] >> wp.uint32(lane)) & wp.uint32(1)) != wp.uint32(0) and tc[s] == ht:
                    d = vec2d(mx[s] - hx, my[s] - hy)
                    P_inv = mat22d(p00[s], p01[s], p10[s], p11[s])
                    if merge_distance2(d, P_inv) <= merge_threshold:
                        hit = 1
                members = lane_ballot(hit)
                free[s] = free[s] & ~members
                for w in range(wp.static(MERGE_WORDS)):
                    if (s * lanes) // 64 == w:
                        row[w] = row[w] | (wp.uint64(members) << wp.uint64((s * lanes) % 64))
        if lane == 0:
            store(heads, base + h, a)
            for w in range(wp.static(MERGE_WORDS)):
                store(rows, base + a, w, row[w])
        h = h + 1
    return h


@wp.func
def in_gate(z: vec2d, h: vec2d, S_inv: mat22d, range_bound: f64, gate_threshold: f64) -> bool:
    """Whether detection z falls in the gate of the component with predicted measurement h:
    the range screen (``range_bound``, stage 1), then d2 <= T_G."""
    dr = z[0] - h[0]
    if dr * dr <= range_bound:
        return mahalanobis2(innovation(z, h), S_inv) <= gate_threshold
    return False


@wp.func
def detected_mass(
    z: vec2d, h: vec2d, S_inv: mat22d, log_norm: f64, w: f64, detection_probability: f64
) -> f64:
    """P_D w q(z) of one gated pair, a term of the detection's denominator (stage 2)."""
    d2 = mahalanobis2(innovation(z, h), S_inv)
    return detection_probability * w * wp.exp(log_norm - f64(0.5) * d2)


def _make_fused_step_kernel(
    one_lane: bool, cuda_max_registers: int | None = None, last_stage: int = 7
) -> wp.Kernel:
    """The fused step kernel for one lane per UE (``one_lane``: the CPU) or several (CUDA);
    ``cuda_max_registers`` caps the registers per thread on CUDA (``__maxnreg__``).

    One body, two kernels: the one-lane stages (insertion sort of the ranges, component-major
    denominators, stage 1's moments read back, running sums) are chosen at code generation
    (``wp.static``), so the several-lane kernel carries none of their code or registers.

    ``last_stage`` < 7 builds a probe, not a filter step: it runs stages 1 .. ``last_stage``
    and reports every UE empty, so what each stage adds to the kernel's time and instruction
    count can be measured (``bench_filter_step.py --kernel-times-only --stage-cut K``).
    """
    if not 1 <= last_stage <= 7:
        raise ValueError(f"last_stage: {last_stage} is not a stage (1-7)")

    @wp.kernel(enable_backward=False, module="unique", cuda_max_registers=cuda_max_registers)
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
        # one lane only (stage 3 reads them back there, several lanes recompute them): the
        # predicted moments, Kalman gain and posterior covariance
        pred_mean: wp.array(dtype=vec2d),
        pred_cov: wp.array(dtype=mat22d),
        gain: wp.array(dtype=mat22d),
        post_cov: wp.array(dtype=mat22d),
        # per-detection (det_off layout): the ranges sorted, and their detections
        range_sorted: wp.array(dtype=f64),
        range_order: wp.array(dtype=i32),
        gate_bits: wp.array2d(dtype=wp.uint64),
        gate_count: wp.array(dtype=i32),
        pair_row: wp.array(dtype=i32),  # the candidate row of the component's first gated pair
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
        type_words: wp.array2d(dtype=wp.uint64),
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
        c0 = load(comp_off, b)
        J = load(comp_off, b + 1) - c0
        d0 = load(det_off, b)
        M = load(det_off, b + 1) - d0
        now = load(ue, b)
        prev = now
        if load(has_prev, b) != 0:
            prev = load(ue_prev, b)
        base = b * cand_slot
        slot = b * max_components + 2 * d0  # phd_kernels.slot_kernel
        fits = M <= MAX_DETECTIONS

        # 1. per component: prediction, update terms and gate bits (phd_kernels.pair_kernel).
        # The detections are sorted by range first (stable; one lane: insertion sort, several:
        # each lane ranks its detections, M <= 128), and each component tests only those in a
        # window around its predicted range that holds every detection the range screen below
        # can pass (~5 of 30 in the service's load)
        if fits and wp.static(one_lane):
            for j in range(M):
                r = load(detections, d0 + j)[0]
                t = int(j)
                while t > 0:
                    if load(range_sorted, d0 + t - 1) <= r:
                        break
                    store(range_sorted, d0 + t, load(range_sorted, d0 + t - 1))
                    store(range_order, d0 + t, load(range_order, d0 + t - 1))
                    t = t - 1
                store(range_sorted, d0 + t, r)
                store(range_order, d0 + t, j)
        elif fits:
            for j in range(lane, M, lanes):
                r = load(detections, d0 + j)[0]
                rank = int(0)
                for e in range(M):
                    r_e = load(detections, d0 + e)[0]
                    if r_e < r or (r_e == r and e < j):
                        rank = rank + 1
                store(range_sorted, d0 + rank, r)
                store(range_order, d0 + rank, j)
        if wp.static(not one_lane):
            barrier()
        if fits:
            for i in range(lane, J, lanes):
                k = c0 + i
                m, P = predict_component(
                    load(means, k), load(covs, k), load(types, k), prev, now, exact
                )
                h, S, Si, Kg, P_post, ln = update_terms(m, P, now, noise)
                store(w_pred, k, survival * load(weights, k))
                store(h_pred, k, h)
                store(S_inv, k, Si)
                store(log_norm, k, ln)
                if wp.static(one_lane):
                    store(pred_mean, k, m)
                    store(pred_cov, k, P)
                    store(gain, k, Kg)
                    store(post_cov, k, P_post)
                # d2 >= nu_r^2 / S_rr (the range marginal), so a pair with nu_r^2 above this bound
                # is outside the gate without its wrapped azimuth; the margin keeps every pair
                # whose computed d2 could round to <= T_G
                range_bound = gate_threshold * S[0, 0] * GATE_SCREEN_MARGIN
                n_gated = int(0)
                low_word = wp.uint64(0)  # detections 0-63 (GATE_WORDS = 2)
                high_word = wp.uint64(0)  # 64-127
                # the window is wider than the screen by far more than rounding can move |dr|
                # or h_r -+ half: the screen itself still decides, as below
                half = wp.sqrt(range_bound) * f64(1.000001) + wp.abs(h[0]) * f64(1e-12)
                lo = int(0)
                hi = int(M)
                while lo < hi:  # the first sorted range >= h_r - half
                    mid = (lo + hi) // 2
                    if load(range_sorted, d0 + mid) < h[0] - half:
                        lo = mid + 1
                    else:
                        hi = mid
                t = lo
                while t < M:
                    if load(range_sorted, d0 + t) > h[0] + half:
                        break
                    j = load(range_order, d0 + t)
                    if in_gate(load(detections, d0 + j), h, Si, range_bound, gate_threshold):
                        if j < 64:
                            low_word = low_word | (ONE << wp.uint64(j))
                        else:
                            high_word = high_word | (ONE << wp.uint64(j - 64))
                        n_gated = n_gated + 1
                    t = t + 1
                store(gate_bits, k, 0, low_word)
                store(gate_bits, k, 1, high_word)
                store(gate_count, k, n_gated)
        barrier()

        n_cand = J
        if fits:
            for i in range(J):
                n_cand = n_cand + load(gate_count, c0 + i)
        ok = fits and n_cand <= cand_slot
        if lane == 0:
            wp.atomic_max(status, 1, n_cand)
            if not ok:
                store(status, 0, 1)

        ok = ok and wp.static(last_stage >= 2)
        # 2. the gated pairs' masses P_D w_i q_ij (lanes over components), each into its
        # candidate row: J + the gated pairs of the components before i (a running sum for one
        # lane, a sum per component for several; so in the stages below: cap rows, birth ranks)
        # + its rank among i's. Then per detection (detection_norm_kernel): lambda_c + the sum of
        # its pairs' masses in order of i; one lane (the CPU) walks the pairs component-major
        if ok:
            pairs_before = int(0)
            for i in range(lane, J, lanes):
                k = c0 + i
                first_pair = pairs_before
                if wp.static(one_lane):
                    pairs_before = pairs_before + load(gate_count, k)
                else:
                    for e in range(i):
                        first_pair = first_pair + load(gate_count, c0 + e)
                pos = base + J + first_pair
                store(pair_row, k, pos)
                if load(gate_count, k) == 0:
                    continue
                h = load(h_pred, k)
                Si = load(S_inv, k)
                ln = load(log_norm, k)
                wi = load(w_pred, k)
                for w in range(GATE_WORDS):
                    bits = load(gate_bits, k, w)
                    while bits != wp.uint64(0):  # the gated detections j, ascending
                        j = 64 * w + lowest_bit(bits)
                        z = load(detections, d0 + j)
                        store(cw, pos, detected_mass(z, h, Si, ln, wi, detection_probability))
                        pos = pos + 1
                        bits = bits & (bits - ONE)
        if wp.static(not one_lane):
            barrier()
        if ok and wp.static(one_lane):
            for j in range(M):
                store(denom, d0 + j, f64(0.0))
                store(det_gated, d0 + j, 0)
            pos = base + J
            for i in range(J):
                k = c0 + i
                for w in range(GATE_WORDS):
                    bits = load(gate_bits, k, w)
                    while bits != wp.uint64(0):
                        j = 64 * w + lowest_bit(bits)
                        store(denom, d0 + j, load(denom, d0 + j) + load(cw, pos))
                        store(det_gated, d0 + j, 1)
                        pos = pos + 1
                        bits = bits & (bits - ONE)
            for j in range(M):
                store(denom, d0 + j, clutter + load(denom, d0 + j))
        elif ok:
            for j in range(lane, M, lanes):
                s = f64(0.0)
                g = int(0)
                j_word = j // 64
                j_bit = ONE << wp.uint64(j % 64)
                for i in range(J):
                    k = c0 + i
                    word = load(gate_bits, k, j_word)
                    if (word & j_bit) != wp.uint64(0):
                        rank = wp.bit_count(word & (j_bit - ONE))  # i's gated pairs before j
                        for w in range(j_word):
                            rank = rank + wp.bit_count(load(gate_bits, k, w))
                        s = s + load(cw, load(pair_row, k) + rank)
                        g = 1
                store(denom, d0 + j, clutter + s)
                store(det_gated, d0 + j, g)
        barrier()

        ok = ok and wp.static(last_stage >= 3)
        # 3. per component: the missed copy, then the gated pairs' posteriors (missed_kernel,
        # detected_kernel): each pair's mass over its detection's denominator. Several lanes
        # recompute the component's moments rather than store them (one lane reads stage 1's
        # back): storing them cost more DRAM traffic than it saved (bench/RESULTS.md)
        if ok:
            for i in range(lane, J, lanes):
                k = c0 + i
                m = vec2d()
                P = mat22d()
                if wp.static(one_lane):
                    m = load(pred_mean, k)
                    P = load(pred_cov, k)
                else:
                    m, P = predict_component(
                        load(means, k), load(covs, k), load(types, k), prev, now, exact
                    )
                wi = load(w_pred, k)
                pos = base + i
                store(cw, pos, (f64(1.0) - detection_probability) * wi)
                store(cm, pos, m)
                store(cP, pos, P)
                store(cP_inv, pos, inverse22(P))
                store(ctype, pos, load(types, k))
                store(cbid, pos, load(birth_ids, k))
                if load(gate_count, k) == 0:
                    continue
                h = load(h_pred, k)
                Kg = mat22d()
                P_post = mat22d()
                if wp.static(one_lane):
                    Kg = load(gain, k)
                    P_post = load(post_cov, k)
                else:
                    _h, _S, _Si, Kg, P_post, _ln = update_terms(m, P, now, noise)
                pos = load(pair_row, k)
                P_post_inv = inverse22(P_post)
                for w in range(GATE_WORDS):
                    bits = load(gate_bits, k, w)
                    while bits != wp.uint64(0):  # the gated detections j, ascending
                        j = 64 * w + lowest_bit(bits)
                        nu = innovation(load(detections, d0 + j), h)
                        store(cw, pos, load(cw, pos) / load(denom, d0 + j))
                        store(cm, pos, posterior_mean(m, Kg, nu))
                        store(cP, pos, P_post)
                        store(cP_inv, pos, P_post_inv)
                        store(ctype, pos, load(types, k))
                        store(cbid, pos, load(birth_ids, k))
                        pos = pos + 1
                        bits = bits & (bits - ONE)
        barrier()

        ok = ok and wp.static(last_stage >= 4)
        # 4. prune and sort by weight, stable, descending (prune_rank_kernel): sorted_cand holds
        # candidate rows; one lane (the CPU) merge-sorts, O(n log n), several lanes rank in
        # parallel, O(n) each, from their registers (lane_weight_ranks) when the rows fit
        end = base + n_cand
        n = int(0)
        if ok and wp.static(one_lane):
            n = sort_by_weight(cw, base, end, prune_threshold, sorted_cand, heads)
        elif ok and n_cand <= MERGE_CHUNKS * lanes:
            n = lane_weight_ranks(cw, base, n_cand, prune_threshold, sorted_cand, lane, lanes)
        elif ok:
            for e in range(base, end):
                if load(cw, e) >= prune_threshold:
                    n = n + 1
            for k in range(base + lane, end, lanes):
                if load(cw, k) >= prune_threshold:
                    rank, _n = weight_rank(cw, base, end, k, prune_threshold)
                    store(sorted_cand, base + rank, k)
        barrier()

        ok = ok and wp.static(last_stage >= 5)
        # 5. merge-gate bit rows per (sorted position, word) (merge_rows_kernel), then the heads
        # (merge_heads_kernel) by one lane; one lane alone (the CPU) does both in one greedy pass
        n_words = (n + 63) // 64  # words past the last candidate stay unread
        if ok and wp.static(one_lane):
            nh_one_lane = greedy_heads(
                sorted_cand, base, n, n_words, cm, cP_inv, ctype, merge_threshold, members, heads
            )
            store(n_heads, b, nh_one_lane)
        in_registers = n <= MERGE_CHUNKS * lanes  # the same for every lane of the block
        if ok and wp.static(not one_lane) and in_registers:
            nh_lanes = lane_greedy_heads(
                sorted_cand,
                base,
                n,
                cm,
                cP_inv,
                ctype,
                merge_threshold,
                members,
                heads,
                lane,
                lanes,
            )
            if lane == 0:
                store(n_heads, b, nh_lanes)
        ok_rows = ok and not in_registers  # more candidates: the merge rows, then the heads
        if ok_rows and wp.static(not one_lane):  # each word's positions of type REFLECTOR
            for w in range(lane, n_words, lanes):
                reflectors = wp.uint64(0)
                for c in range(64 * w, wp.min(64 * w + 64, n)):
                    if load(ctype, load(sorted_cand, base + c)) == REFLECTOR:
                        reflectors = reflectors | (ONE << wp.uint64(c - 64 * w))
                store(type_words, b, w, reflectors)
        if wp.static(not one_lane):
            barrier()
        if ok_rows and wp.static(not one_lane):
            for t in range(lane, n * n_words, lanes):
                a = t // n_words
                w = t % n_words
                # a merge needs equal types: visit only the word's positions on a's side of
                # its reflector bits, about half of them (the type test still decides)
                same_side = load(type_words, b, w)
                if load(ctype, load(sorted_cand, base + a)) != REFLECTOR:
                    same_side = ~same_side
                row_word = merge_row_word(
                    sorted_cand, base, a, w, n, cm, cP_inv, ctype, merge_threshold, same_side
                )
                store(members, base + a, w, row_word)
        barrier()
        if ok_rows and wp.static(not one_lane) and lane == 0:
            store(n_heads, b, pick_heads(members, base, n, n_words, heads))
        barrier()

        ok = ok and wp.static(last_stage >= 6)
        # 6. per cluster: moment matching (merge_clusters_kernel), the cap, the write
        nh = int(0)
        if ok:
            nh = load(n_heads, b)
            for hc in range(lane, nh, lanes):
                a = load(heads, base + hc)
                if nh == n:
                    ii = load(sorted_cand, base + a)
                    store(sw, base + hc, load(cw, ii))
                    store(sm, base + hc, load(cm, ii))
                    store(sP, base + hc, load(cP, ii))
                else:
                    wsum, mu, P = cluster_moments(
                        members, base + a, sorted_cand, base, a, n, cw, cm, cP
                    )
                    store(sw, base + hc, wsum)
                    store(sm, base + hc, mu)
                    store(sP, base + hc, P)
        barrier()
        if ok:  # cap_keep_kernel
            for hc in range(lane, nh, lanes):
                store(keep, base + hc, cap_keep(sw, base, nh, hc, max_components))
        barrier()
        post = wp.min(nh, max_components)
        if ok:  # cap_write_kernel
            kept_before = int(0)
            for hc in range(lane, nh, lanes):
                if load(keep, base + hc) != 0:
                    dst = slot + kept_before
                    if wp.static(one_lane):
                        kept_before = kept_before + 1
                    else:
                        for e in range(hc):
                            dst = dst + load(keep, base + e)
                    first = load(sorted_cand, base + load(heads, base + hc))
                    store(ow, dst, load(sw, base + hc))
                    store(om, dst, load(sm, base + hc))
                    store(oP, dst, load(sP, base + hc))
                    store(otype, dst, load(ctype, first))
                    store(obid, dst, load(cbid, first))
        ok = ok and wp.static(last_stage >= 7)
        if ok:
            # 7. per detection: births of the ungated ones after the posterior (births_kernel)
            n_birth = int(0)
            for j in range(M):
                if load(det_gated, d0 + j) == 0:
                    n_birth = n_birth + 1
            bid0 = load(next_birth_id, b)
            births_before = int(0)
            for j in range(lane, M, lanes):
                if load(det_gated, d0 + j) == 0:
                    rank = births_before
                    if wp.static(one_lane):
                        births_before = births_before + 1
                    else:
                        for e in range(j):
                            if load(det_gated, d0 + e) == 0:
                                rank = rank + 1
                    m, P = birth_component(load(detections, d0 + j), now, noise)
                    for blk in range(2):
                        dst_b = slot + post + blk * n_birth + rank
                        store(ow, dst_b, birth_weight)
                        store(om, dst_b, m)
                        store(oP, dst_b, P)
                        store(otype, dst_b, blk)
                        store(obid, dst_b, bid0 + wp.int64(rank))
            if lane == 0:
                store(post_count, b, post)
                store(birth_count, b, n_birth)
                store(total_count, b, post + 2 * n_birth)
                store(next_birth_out, b, bid0 + wp.int64(n_birth))
        if wp.static(last_stage < 7) and lane == 0:  # a probe: every UE empty
            store(post_count, b, 0)
            store(birth_count, b, 0)
            store(total_count, b, 0)
            store(next_birth_out, b, load(next_birth_id, b))

    return fused_step_kernel


fused_step_kernel = _make_fused_step_kernel(one_lane=False, cuda_max_registers=CUDA_MAX_REGISTERS)
fused_step_kernel_one_lane = _make_fused_step_kernel(one_lane=True)  # block_dim 1 (CPU)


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
