"""Row selection for the flat arrays of mixtures and landmark tables.

numpy's fancy and boolean indexing of rows that are small arrays (a mean's 2 values, a
covariance's 4) takes a slow general path: on 20 000 rows of a (J, 2, 2) array it costs
~10x as much as ``np.take(..., axis=0)`` (bench/RESULTS.md). A step of many UEs selects such
rows several times, so the flat types select through :func:`take_rows`.
"""

import numpy as np


def row_index(rows: slice | np.ndarray | list, n: int) -> slice | np.ndarray:
    """``rows`` of a table of n rows as a slice or an index array: a boolean mask (of exactly
    n entries) becomes the indices of its True entries."""
    if isinstance(rows, slice):
        return rows
    rows = np.asarray(rows)
    if rows.dtype == np.bool_:
        if rows.shape != (n,):
            raise IndexError(f"a boolean row mask of shape {rows.shape} for {n} rows")
        return np.flatnonzero(rows)
    return rows.astype(np.intp, copy=False) if rows.size == 0 else rows


def take_rows(array: np.ndarray, rows: slice | np.ndarray) -> np.ndarray:
    """``array[rows]`` along the first axis, for a slice or an index array of
    :func:`row_index` (a copy for an index array, as fancy indexing gives)."""
    if isinstance(rows, slice):
        return array[rows]
    return np.take(array, rows, axis=0)
