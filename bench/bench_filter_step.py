"""Throughput of one EK-PHD step: numpy reference vs Warp CPU vs Warp CUDA.

    python bench/bench_filter_step.py --out out/bench              # CPU only (quick sizes)
    PYTHONPATH=/tmp/site:. python bench/bench_filter_step.py --device cuda:0 --out DIR
    ncu -k regex:fused_step_kernel -c 4 --section Occupancy ... \
        python bench/bench_filter_step.py --device cuda:0 --kernel-times-only
    # what stage K adds: the kernel cut short after it (K = 1 .. 7; 7 is the whole kernel)
    ncu -k regex:fused_step_kernel --launch-skip 1 -c 1 --metrics smsp__inst_executed.sum \
        python bench/bench_filter_step.py --device cuda:0 --kernel-times-only --stage-cut K

Synthetic batches (radarmap.kernels.synthetic.dense_batch): J components per UE near
landmarks, M detections per UE of which ~80 % come from those landmarks. Every timed step
starts from the same state (a copy made outside the clock; the device paths step one batch,
set back with ``DeviceMixtureBatch.assign`` outside the clock, so that they time a stepper's
steady state: its output sets made, nothing allocated). Times are medians over repeats
after a warm-up, with wp.synchronize_device before each clock read.

Paths: "numpy" = NumpyBatchStepper.step; "numpy-vectorized" = VectorizedBatchStepper.step (all
B UEs at once); "warp-list" = WarpBatchStepper.step (uploads the list of FilterState,
downloads list[StepResult]); "warp-device" = DeviceMixtureBatch.step with inputs already on
the device (the throughput path: the fused one-block-per-UE kernel of
radarmap.kernels.fused_step); "warp-device-multi" = the same with ``fused=False`` (the
multi-launch step, one kernel per stage). On CUDA the fused kernel's lanes per UE are also
swept at B = 10 000, one such step is split by kernel with Warp's CUDA activity timer, and the
fused kernel is timed by its register cap per thread (fused_step.CUDA_MAX_REGISTERS).
"""

import argparse
import contextlib
import copy
import json
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

from benchlib import REPO, use_source_tree

use_source_tree()
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from radarmap.filter.config import PhdConfig  # noqa: E402
from radarmap.filter.phd import FilterState, NumpyBatchStepper  # noqa: E402
from radarmap.filter.vectorized import VectorizedBatchStepper  # noqa: E402
from radarmap.kernels import batch as kb  # noqa: E402
from radarmap.kernels import fused_step, synthetic  # noqa: E402

H100_BANDWIDTH = 3.35e12  # bytes/s, H100 SXM HBM3
BANDWIDTH = {"H100": H100_BANDWIDTH, "H200": 4.8e12}  # bytes/s by card name (H200: HBM3e)
COMPONENT_BYTES = 8 + 16 + 32 + 4 + 8  # weight, mean, cov, type (int32), birth id
UE_STATE_BYTES = 16 + 4 + 8 + 8  # ue_prev, has_prev, next_birth_id, steps


def median_time(fn, setup, repeats: int, device: str | None) -> float:
    """Median seconds of fn(setup()) over repeats, after one warm-up."""
    fn(setup())
    times = []
    for _ in range(repeats):
        arg = setup()
        if device:
            wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn(arg)
        if device:
            wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def steady_step_time(batch0, args: tuple, repeats: int, device: str) -> float:
    """Median seconds of one step of a batch set to ``batch0``'s state before each
    (``assign``): the steady state of a stepper, whose two output sets the first steps made."""
    batch = batch0.copy()
    batch.step(*args)

    def reset():
        batch.assign(batch0)
        return batch

    return median_time(lambda b: b.step(*args), reset, repeats, device)


def components(batch) -> int:
    """Components in use (the device arrays may be longer: a capacity)."""
    off = batch.mixtures.offsets
    return int(off[off.shape[0] - 1 :].numpy()[0])


def step_bytes(batch, out_batch, n_det: int) -> int:
    """Bytes one step must move: every input read once, every output written once.

    In: components (68 B each), comp offsets, per-UE state (36 B), UE positions (16 B),
    detection offsets, detections (16 B). Out: new components (68 B), new offsets, per-UE
    state, per-detection gated flags (4 B), per-UE posterior and birth counts (4 + 4 B).
    Intermediates (pairs, candidates) are not counted: a fused kernel need not store them.
    """
    B = batch.num_ues
    n_in = components(batch)
    n_out = components(out_batch)
    read = n_in * COMPONENT_BYTES + 4 * (B + 1) + B * (UE_STATE_BYTES + 16) + 4 * (B + 1)
    read += 16 * n_det
    write = n_out * COMPONENT_BYTES + 4 * (B + 1) + B * (UE_STATE_BYTES + 8) + 4 * n_det
    return read + write


def bench_case(B: int, J: int, M: int, devices: list[str], repeats: int, numpy_max: int) -> dict:
    states, ue, dets = synthetic.dense_batch(B, J, M, seed=B + 7 * J + 13 * M)
    row: dict = {"B": B, "J": J, "M": M}
    # numpy: a subset of at most numpy_max UEs, scaled to B
    sub = min(B, numpy_max)
    stepper = NumpyBatchStepper()
    t = median_time(
        lambda s: stepper.step(s, ue[:sub], dets[:sub]),
        lambda: copy.deepcopy(states[:sub]),
        repeats,
        None,
    )
    row["numpy"] = {"step_s": t * B / sub, "timed_ues": sub}
    vectorized = VectorizedBatchStepper()
    t = median_time(
        lambda s: vectorized.step(s, ue, dets), lambda: copy.deepcopy(states), repeats, None
    )
    row["numpy-vectorized"] = {"step_s": t}
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    flat = np.concatenate(dets)
    for device in devices:
        ws = kb.WarpBatchStepper(device=device, fused=True)
        if B <= 10_000:
            t = median_time(
                lambda s, ws=ws: ws.step(s, ue, dets),
                lambda: copy.deepcopy(states),
                max(1, repeats // 2) if B >= 10_000 else repeats,
                device,
            )
            row[f"warp-list:{device}"] = {"step_s": t}
        ue_d = wp.array(ue, dtype=wp.vec2d, device=device)
        off_d = wp.array(det_off, dtype=wp.int32, device=device)
        z_d = wp.array(flat, dtype=wp.vec2d, device=device)
        for path, fused in (("warp-device", True), ("warp-device-multi", False)):
            batch0 = kb.DeviceMixtureBatch.from_states(states, device=device, fused=fused)
            t = steady_step_time(batch0, (ue_d, off_d, z_d), repeats, device)
            after = batch0.copy()
            after.step(ue_d, off_d, z_d)
            nbytes = step_bytes(batch0, after, len(flat))
            row[f"{path}:{device}"] = {
                "step_s": t,
                "bytes": nbytes,
                "floor_s": nbytes / card_bandwidth(device),
                "components_out": components(after),
                "multi_launch_ran": after.capacity.pairs > 0,
            }
    return row


def card_bandwidth(device: str) -> float:
    """Memory bandwidth of the device's card (bytes/s); the H100's for unknown cards."""
    name = str(wp.get_device(device).name)
    return next((bw for key, bw in BANDWIDTH.items() if key in name), H100_BANDWIDTH)


def dense_10k_args(device: str) -> tuple[list[FilterState], tuple[wp.array, ...]]:
    """The B = 10 000, J = 50, M = 30 batch's states and its step inputs on ``device``."""
    states, ue, dets = synthetic.dense_batch(10_000, 50, 30, seed=10_000 + 7 * 50 + 13 * 30)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    args = (
        wp.array(ue, dtype=wp.vec2d, device=device),
        wp.array(det_off, dtype=wp.int32, device=device),
        wp.array(np.concatenate(dets), dtype=wp.vec2d, device=device),
    )
    return states, args


def block_dim_sweep(device: str, repeats: int, block_dims=(8, 16, 32)) -> dict[int, float]:
    """Seconds per fused B = 10 000, J = 50, M = 30 step by lanes per UE."""
    states, args = dense_10k_args(device)
    out = {}
    for block_dim in block_dims:
        batch0 = kb.DeviceMixtureBatch.from_states(
            states, device=device, fused=True, block_dim=block_dim
        )
        out[block_dim] = steady_step_time(batch0, args, repeats, device)
    return out


def step_device_ms(
    states: list[FilterState], args: tuple[wp.array, ...], device: str, block_dim: int
) -> dict[str, float]:
    """Device milliseconds by kernel (and copy) of one fused step of ``states`` after a
    warm-up, largest first: Warp's CUDA activity timer, so the kernels alone apart from the
    host's launch work."""
    batch0 = kb.DeviceMixtureBatch.from_states(
        states, device=device, fused=True, block_dim=block_dim
    )
    batch = batch0.copy()
    for _ in range(2):  # the batch's two output sets, each launch on batch0's state
        batch.step(*args)
        batch.assign(batch0)
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    batch.step(*args)
    wp.synchronize_device(device)
    per_kernel: dict[str, float] = {}
    for r in wp.timing_end():
        per_kernel[r.name] = per_kernel.get(r.name, 0.0) + r.elapsed
    return dict(sorted(per_kernel.items(), key=lambda kv: -kv[1]))


def kernel_times(device: str, block_dims=(16, 32)) -> dict[int, dict[str, float]]:
    """:func:`step_device_ms` of one fused B = 10 000 step by lanes per UE."""
    states, args = dense_10k_args(device)
    return {bd: step_device_ms(states, args, device, bd) for bd in block_dims}


@contextlib.contextmanager
def several_lane_kernel(**options: object) -> Iterator[None]:
    """The module's several-lane fused kernel replaced, for the block, by
    ``fused_step._make_fused_step_kernel(one_lane=False, **options)``; restored after."""
    default = fused_step.fused_step_kernel
    fused_step.fused_step_kernel = fused_step._make_fused_step_kernel(one_lane=False, **options)
    try:
        yield
    finally:
        fused_step.fused_step_kernel = default


def cut_kernel_times(device: str, last_stage: int) -> dict[str, float]:
    """:func:`step_device_ms` of one B = 10 000 step at 32 lanes whose fused kernel stops
    after ``last_stage`` (``fused_step._make_fused_step_kernel``: a probe whose UEs come out
    empty)."""
    states, args = dense_10k_args(device)
    cap = fused_step.CUDA_MAX_REGISTERS
    with several_lane_kernel(cuda_max_registers=cap, last_stage=last_stage):
        return step_device_ms(states, args, device, 32)


def register_cap_sweep(
    device: str, repeats: int, caps: tuple[int | None, ...] = (None, 72, 80, 96, 112, 128)
) -> dict[str, float]:
    """Device milliseconds of the fused kernel in one B = 10 000, J = 50, M = 30 step (32
    lanes) by its register cap per thread (``None``: the compiler's choice), medians of
    ``repeats``; each cap's kernel replaces the module's for the run."""
    states, args = dense_10k_args(device)
    out = {}
    for cap in caps:
        with several_lane_kernel(cuda_max_registers=cap):
            runs = [step_device_ms(states, args, device, 32) for _ in range(repeats)]
        fused = [next(v for k, v in r.items() if "fused_step" in k) for r in runs]
        out[str(cap)] = statistics.median(fused)
    return out


def stage_profile(
    B: int, J: int, M: int, device: str, repeats: int, fused: bool = False
) -> dict[str, float]:
    """Mean seconds per stage of DeviceMixtureBatch.step (synchronised after each stage; the
    multi-launch step by default, whose stages are kernels of their own)."""
    states, ue, dets = synthetic.dense_batch(B, J, M, seed=B + 7 * J + 13 * M)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    batch0 = kb.DeviceMixtureBatch.from_states(states, device=device, fused=fused)
    args = (
        wp.array(ue, dtype=wp.vec2d, device=device),
        wp.array(det_off, dtype=wp.int32, device=device),
        wp.array(np.concatenate(dets), dtype=wp.vec2d, device=device),
    )
    batch0.copy().step(*args)  # warm-up
    times: dict[str, float] = {}
    for _ in range(repeats):
        batch0.copy().step(*args, stage_times=times)
    return {name: t / repeats for name, t in times.items()}


def host_overhead(device: str, repeats: int) -> float:
    """Step time of one UE with one component and one detection, inputs already on the
    device: launch and sync overhead (the fused step, in its steady state)."""
    states, ue, dets = synthetic.dense_batch(1, 1, 1, seed=3)
    batch0 = kb.DeviceMixtureBatch.from_states(states, device=device, fused=True)
    off = np.array([0, 1], dtype=np.int32)
    inputs = ((ue, wp.vec2d), (off, wp.int32), (np.concatenate(dets), wp.vec2d))
    args = tuple(wp.array(a, dtype=t, device=device) for a, t in inputs)
    return steady_step_time(batch0, args, repeats, device)


def check_against_numpy(device: str) -> dict:
    """The Warp stepper on ``device`` against the numpy reference, step by step from the same
    state (chained steps amplify rounding): the 10 steps of a 300-UE corridor walk and one
    dense B = 2000, J = 50, M = 30 step, each by the fused and by the multi-launch step.
    ``ok``: equal component counts, weights and means within the kernel tests' tolerance
    (rtol 1e-9, atol 1e-12)."""
    config = PhdConfig()
    ok, worst = True, 0.0

    def compare(ref_states, got_states) -> None:
        nonlocal ok, worst
        for a, b in zip(ref_states, got_states, strict=True):
            if len(a.mixture) != len(b.mixture):
                ok = False
                continue
            for x, y in (
                (a.mixture.weights, b.mixture.weights),
                (a.mixture.means, b.mixture.means),
            ):
                ok &= bool(np.allclose(y, x, rtol=1e-9, atol=1e-12))
                big = np.abs(x) > 1e-6
                if big.any():
                    worst = max(worst, float(np.max(np.abs(x - y)[big] / np.abs(x)[big])))

    walk = synthetic.corridor_walk(300, 10, seed=3)
    ref = [FilterState() for _ in range(300)]
    numpy_stepper = NumpyBatchStepper(config)
    warp_steppers = [kb.WarpBatchStepper(config, device, fused=f) for f in (True, False)]
    for ue, dets in walk:
        gots = [copy.deepcopy(ref) for _ in warp_steppers]
        numpy_stepper.step(ref, ue, dets)
        for stepper, got in zip(warp_steppers, gots, strict=True):
            stepper.step(got, ue, dets)
            compare(ref, got)
    states, ue, dets = synthetic.dense_batch(2000, 50, 30, seed=4)
    ref = copy.deepcopy(states)
    numpy_stepper.step(ref, ue, dets)
    for fused in (True, False):
        got = copy.deepcopy(states)
        kb.WarpBatchStepper(config, device, fused=fused).step(got, ue, dets)
        compare(ref, got)
    return {"ok": ok, "max_rel_err_above_1e-6": worst}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", action="append", default=None,
                        help="extra Warp device(s), e.g. cuda:0 (cpu is always run)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--numpy-max", type=int, default=300,
                        help="numpy times at most this many UEs, scaled to B")  # fmt: skip
    parser.add_argument("--cpu-max-batch", type=int, default=10_000,
                        help="largest batch also timed on the Warp CPU device")  # fmt: skip
    parser.add_argument("--skip-cpu", action="store_true",
                        help="no Warp CPU device (slimmed Warp on the GPU machine)")  # fmt: skip
    parser.add_argument("--kernel-times-only", action="store_true",
                        help="only split one fused B = 10 000 step by kernel (CUDA devices); "
                        "short enough to run under ncu")  # fmt: skip
    parser.add_argument("--stage-cut", type=int, default=None, metavar="K",
                        help="with --kernel-times-only: the fused kernel cut short after stage "
                        "K (1-7, 7 the whole kernel), 32 lanes, under ncu for what each stage "
                        "adds (fused_step's docstring lists the stages)")  # fmt: skip
    parser.add_argument("--quick", action="store_true",
                        help="only B = 10 000 (J = 50, M = 30), the numpy check, the 32/64-lane "
                        "sweep and the kernel split: what a short GPU call can hold")  # fmt: skip
    args = parser.parse_args()
    if args.stage_cut is not None and not args.kernel_times_only:
        parser.error("--stage-cut: only with --kernel-times-only")
    kb.init_warp()
    extra = [d for d in (args.device or []) if d != "cpu"]
    if args.kernel_times_only:
        for d in extra:
            if args.stage_cut is None:
                times = kernel_times(d)
            else:
                times = {32: cut_kernel_times(d, args.stage_cut)}
            print(f"{d}: device ms by kernel, one fused B=10000 step:", json.dumps(times))
        return
    rows = []
    cases = [(1, 50, 30), (100, 50, 30), (10_000, 50, 30)]
    sweep = [(100, J, 30) for J in (10, 200)] + [(100, 50, M) for M in (10, 100)]
    if args.quick:
        cases, sweep = cases[-1:], []
    for B, J, M in cases + sweep:
        devices = (["cpu"] if B <= args.cpu_max_batch and not args.skip_cpu else []) + extra
        reps = 3 if B >= 10_000 else (max(args.repeats, 200) if B == 1 else args.repeats)
        row = bench_case(B, J, M, devices, reps, args.numpy_max)
        rows.append(row)
        print(json.dumps(row), flush=True)
    warp_devices = ([] if args.skip_cpu else ["cpu"]) + extra
    checks = {d: check_against_numpy(d) for d in extra}
    for d, c in checks.items():
        print(f"check {d} against numpy: {json.dumps(c)}", flush=True)
    overhead = {d: host_overhead(d, 20) for d in warp_devices}
    stages = {} if args.quick else {d: stage_profile(10_000, 50, 30, d, 3) for d in extra}
    cpu_stages = {} if args.skip_cpu or args.quick else stage_profile(300, 50, 30, "cpu", 3)
    lanes = (16, 32) if args.quick else (8, 16, 32)
    sweeps = {d: block_dim_sweep(d, 5, lanes) for d in extra}
    cuda = [d for d in extra if wp.get_device(d).is_cuda]
    kernels_ms = {d: kernel_times(d) for d in cuda}
    reg_caps = {d: register_cap_sweep(d, 3) for d in cuda}

    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "warp": wp.__version__,
        "devices": {d: str(wp.get_device(d).name) for d in warp_devices},
        "rows": rows,
        "check_against_numpy": checks,
        "host_overhead_s": overhead,
        "stage_s_B10000": stages,
        "stage_s_cpu_B300": cpu_stages,
        "fused_block_dim_s_B10000": sweeps,
        "fused_kernel_ms_B10000": kernels_ms,
        "fused_kernel_ms_by_register_cap_B10000": reg_caps,
    }
    (args.out / "bench_filter_step.json").write_text(json.dumps(result, indent=2))

    if cpu_stages:
        ms = {k: round(v * 1e3, 2) for k, v in sorted(cpu_stages.items(), key=lambda kv: -kv[1])}
        print(f"\nWarp CPU stages (multi-launch), B = 300, J = 50, M = 30 (ms): {ms}")
    print("\nUE-steps/s (time per step), J components and M detections per UE")
    paths = ["numpy", "numpy-vectorized"]
    paths += [] if args.skip_cpu else ["warp-list:cpu", "warp-device:cpu", "warp-device-multi:cpu"]
    for d in extra:
        paths += [f"warp-list:{d}", f"warp-device:{d}", f"warp-device-multi:{d}"]
    print(f"{'B':>6} {'J':>4} {'M':>4} " + " ".join(f"{p:>24}" for p in paths))
    for row in rows:
        cells = []
        for p in paths:
            if p in row:
                t = row[p]["step_s"]
                cells.append(f"{row['B'] / t:>11.3g} ({t * 1e3:>8.3f} ms)")
            else:
                cells.append(f"{'-':>24}")
        print(f"{row['B']:>6} {row['J']:>4} {row['M']:>4} " + " ".join(cells))
    for d in extra:
        print(f"\n{d}: measured vs its bandwidth floor ({card_bandwidth(d) / 1e12:.2f} TB/s)")
        for row in rows:
            r = row.get(f"warp-device:{d}")
            if r:
                print(
                    f"B={row['B']:>6} J={row['J']:>4} M={row['M']:>4}: {r['bytes'] / 1e6:8.2f} MB,"
                    f" floor {r['floor_s'] * 1e6:8.1f} us, measured {r['step_s'] * 1e6:9.1f}"
                    f" us ({r['step_s'] / r['floor_s']:6.1f}x floor)"
                    + (" [multi-launch fallback]" if r["multi_launch_ran"] else "")
                )
        print(f"{d}: fused B=10000 step by lanes per UE:",
              ", ".join(f"{k}: {t * 1e6:.0f} us" for k, t in sweeps[d].items()))  # fmt: skip
        for block_dim, per_kernel in kernels_ms.get(d, {}).items():
            print(f"{d}: device time of one fused B=10000 step, {block_dim} lanes (ms):",
                  ", ".join(f"{k}: {t:.3f}" for k, t in per_kernel.items()))  # fmt: skip
        if d in reg_caps:
            print(f"{d}: fused kernel of one B=10000 step (32 lanes) by register cap (ms):",
                  ", ".join(f"{k}: {t:.3f}" for k, t in reg_caps[d].items()))  # fmt: skip
    for d, per_stage in stages.items():
        total = sum(per_stage.values())
        print(f"\n{d}: stages of one B=10000, J=50, M=30 step (synchronised, {total * 1e3:.2f} ms)")
        for name, t in per_stage.items():
            print(f"  {name:>14}: {t * 1e3:8.3f} ms ({t / total:5.1%})")
    print("\nhost overhead (B=1, J=1, M=1 device step):",
          ", ".join(f"{d}: {t * 1e6:.0f} us" for d, t in overhead.items()))  # fmt: skip
    print(f"numpy rows for B > {args.numpy_max} time {args.numpy_max} UEs and scale linearly")


if __name__ == "__main__":
    main()
