"""One GM-PHD scan of Stone Soup 1.9.1 vs radarmap's numpy and Warp (CPU) steppers, one UE.

    .venv/bin/pip install stonesoup==1.9.1
    python bench/bench_stonesoup.py --out out/bench

Same single-UE input for all three (radarmap.kernels.synthetic.dense_batch(1, J, M)): J
components near landmarks, M range-azimuth detections (~80 % from landmarks). Stone Soup runs
the PointProcessMultiTargetTracker pieces: ExtendedKalmanPredictor (static landmarks),
GaussianMixtureHypothesiser over a DistanceHypothesiser (Mahalanobis gate sqrt(T_G)) with
CartesianToBearingRange and ExtendedKalmanUpdater, PHDUpdater, GaussianMixtureReducer, and a
measurement-driven birth per ungated detection. Every timed scan starts from the same state.
"""

import argparse
import copy
import datetime
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import numpy as np  # noqa: E402
from bench_filter_step import kb, synthetic  # noqa: E402  (adds the repo root to sys.path)
from stonesoup.hypothesiser.distance import DistanceHypothesiser  # noqa: E402
from stonesoup.hypothesiser.gaussianmixture import GaussianMixtureHypothesiser  # noqa: E402
from stonesoup.measures import Mahalanobis  # noqa: E402
from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer  # noqa: E402
from stonesoup.models.measurement.nonlinear import CartesianToBearingRange  # noqa: E402
from stonesoup.models.transition.linear import (  # noqa: E402
    CombinedLinearGaussianTransitionModel,
    RandomWalk,
)
from stonesoup.predictor.kalman import ExtendedKalmanPredictor  # noqa: E402
from stonesoup.types.detection import Detection  # noqa: E402
from stonesoup.types.state import TaggedWeightedGaussianState  # noqa: E402
from stonesoup.updater.kalman import ExtendedKalmanUpdater  # noqa: E402
from stonesoup.updater.pointprocess import PHDUpdater  # noqa: E402

from radarmap.filter.config import PhdConfig  # noqa: E402
from radarmap.filter.phd import NumpyBatchStepper  # noqa: E402


class StoneSoupPhd:
    """Stone Soup's GM-PHD pieces with radarmap's parameters."""

    def __init__(self, config: PhdConfig, ue_xy: np.ndarray) -> None:
        sigma = config.measurement_cov
        self.model = CartesianToBearingRange(
            ndim_state=2,
            mapping=(0, 1),
            noise_covar=np.diag([sigma[1, 1], sigma[0, 0]]),  # [bearing, range]
            translation_offset=np.asarray(ue_xy, dtype=float).reshape(2, 1),
        )
        transition = CombinedLinearGaussianTransitionModel([RandomWalk(1e-12), RandomWalk(1e-12)])
        predictor = ExtendedKalmanPredictor(transition)
        updater = ExtendedKalmanUpdater(self.model)
        base = DistanceHypothesiser(
            predictor, updater, Mahalanobis(), missed_distance=np.sqrt(config.gate_threshold)
        )
        self.hypothesiser = GaussianMixtureHypothesiser(base, order_by_detection=True)
        self.updater = PHDUpdater(
            updater,
            clutter_spatial_density=config.clutter_intensity,
            prob_detection=config.detection_probability,
            prob_survival=config.survival_probability,
        )
        self.reducer = GaussianMixtureReducer(
            prune_threshold=config.prune_threshold,
            pruning=True,
            merge_threshold=config.merge_threshold,
            merging=True,
            max_number_components=config.max_components,
        )
        self.birth_weight = config.birth_weight
        self.sigma = sigma
        self.ue = np.asarray(ue_xy, dtype=float)

    def scan(self, components: list, detections: set, timestamp: datetime.datetime) -> list:
        hypotheses = self.hypothesiser.hypothesise(components, detections, timestamp)
        reduced = list(self.reducer.reduce(self.updater.update(hypotheses)))
        gated = {h.measurement for multi in hypotheses for h in multi if h}
        for detection in detections - gated:  # no component gated it: births
            bearing, rng = np.asarray(detection.state_vector, dtype=float).ravel()
            c, s = np.cos(bearing), np.sin(bearing)
            G = np.array([[c, -rng * s], [s, rng * c]])
            mean = self.ue + rng * np.array([c, s])
            reduced.append(
                TaggedWeightedGaussianState(
                    mean.reshape(2, 1),
                    G @ self.sigma @ G.T,
                    weight=self.birth_weight,
                    tag=TaggedWeightedGaussianState.BIRTH,
                    timestamp=timestamp,
                )
            )
        return reduced


def median_time(fn, setup, repeats: int) -> float:
    fn(setup())
    times = []
    for _ in range(repeats):
        arg = setup()
        t0 = time.perf_counter()
        fn(arg)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", default="50x30,26x10", help="JxM cases")
    args = parser.parse_args()
    kb.init_warp()
    config = PhdConfig()
    rows = []
    for case in args.sizes.split(","):
        J, M = (int(v) for v in case.split("x"))
        states, ue, dets = synthetic.dense_batch(1, J, M, seed=5)
        t0 = datetime.datetime(2021, 1, 1)
        t1 = t0 + datetime.timedelta(seconds=1)
        ss = StoneSoupPhd(config, ue[0])
        m = states[0].mixture
        comps = [
            TaggedWeightedGaussianState(
                m.means[i].reshape(2, 1), m.covs[i], weight=m.weights[i], tag=str(i), timestamp=t0
            )
            for i in range(J)
        ]
        detections = {
            Detection(np.array([[z[1]], [z[0]]]), timestamp=t1, measurement_model=ss.model)
            for z in dets[0]
        }
        row = {"J": J, "M": M}
        row["stonesoup_s"] = median_time(
            lambda c, ss=ss, d=detections, t=t1: ss.scan(c, d, t), lambda c=comps: list(c), 3
        )
        numpy_stepper = NumpyBatchStepper(config)
        row["numpy_s"] = median_time(
            lambda s, n=numpy_stepper, u=ue, d=dets: n.step(s, u, d),
            lambda s=states: copy.deepcopy(s),
            args.repeats,
        )
        warp_stepper = kb.WarpBatchStepper(config, "cpu")
        row["warp_list_cpu_s"] = median_time(
            lambda s, w=warp_stepper, u=ue, d=dets: w.step(s, u, d),
            lambda s=states: copy.deepcopy(s),
            args.repeats,
        )
        batch0 = kb.DeviceMixtureBatch.from_states(states, config, "cpu")
        off = np.array([0, M], dtype=np.int32)
        z = dets[0]
        row["warp_device_cpu_s"] = median_time(
            lambda b, u=ue, o=off, z=z: b.step(u, o, z), batch0.copy, args.repeats
        )
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_stonesoup.json").write_text(json.dumps(rows, indent=2))
    print("\nper scan, one UE (speed-up over Stone Soup 1.9.1)")
    print(f"{'J':>4} {'M':>4} {'stonesoup':>12} {'numpy':>18} {'warp-list cpu':>18} "
          f"{'warp-device cpu':>18}")  # fmt: skip
    for r in rows:
        ss = r["stonesoup_s"]
        cells = [
            f"{r[k] * 1e3:8.3f} ms ({ss / r[k]:4.0f}x)"
            for k in ("numpy_s", "warp_list_cpu_s", "warp_device_cpu_s")
        ]
        print(f"{r['J']:>4} {r['M']:>4} {ss * 1e3:9.2f} ms " + " ".join(cells))


if __name__ == "__main__":
    main()
