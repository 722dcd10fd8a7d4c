"""Row selection of a step's flat arrays: numpy's boolean and fancy indexing against
``np.take(..., axis=0)`` (radarmap.rows), for the shapes a step of 300 UEs selects.

    .venv/bin/python bench/bench_rows.py --rows 20000

Prints microseconds per selection of ~90 % of the rows, per array shape.
"""

from __future__ import annotations

import argparse
import json
import timeit

import numpy as np
from benchlib import use_source_tree

use_source_tree()
from radarmap.rows import row_index, take_rows  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    mask = rng.random(args.rows) < 0.9
    out = {"rows": args.rows, "selected": int(mask.sum())}
    for name, shape in (("weights", ()), ("means", (2,)), ("covs", (2, 2))):
        array = rng.random((args.rows, *shape))

        def us(fn) -> float:
            return round(timeit.timeit(fn, number=args.repeats) / args.repeats * 1e6, 1)

        out[name] = {
            "boolean_mask_us": us(lambda: array[mask]),  # noqa: B023
            "take_rows_us": us(lambda: take_rows(array, row_index(mask, args.rows))),  # noqa: B023
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
