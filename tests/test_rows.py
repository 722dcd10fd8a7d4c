"""radarmap.rows: row selection equals numpy's own indexing, for every kind of row index."""

import numpy as np
import pytest

from radarmap.filter.mixture import GaussianMixture
from radarmap.rows import row_index, take_rows


@pytest.mark.parametrize("shape", [(50,), (50, 2), (50, 2, 2)])
def test_take_rows_equals_fancy_indexing(shape):
    rng = np.random.default_rng(7)
    array = rng.normal(size=shape)
    mask = rng.random(50) < 0.4
    for rows in (mask, np.flatnonzero(mask)[::-1], np.array([3, 3, -1]), slice(5, 20), []):
        got = take_rows(array, row_index(rows, 50))
        np.testing.assert_array_equal(got, array[np.asarray(rows, dtype=np.intp)]
                                      if isinstance(rows, list) else array[rows])  # fmt: skip
        assert got.dtype == array.dtype and got.shape[1:] == array.shape[1:]


def test_a_boolean_mask_must_cover_every_row():
    with pytest.raises(IndexError, match="shape"):
        row_index(np.ones(49, dtype=bool), 50)
    with pytest.raises(IndexError):
        take_rows(np.zeros((4, 2)), row_index([0, 4], 4))


def test_mixture_select_copies_for_indices_and_views_for_slices():
    rng = np.random.default_rng(3)
    n = 12
    m = GaussianMixture(rng.random(n), rng.random((n, 2)), rng.random((n, 2, 2)),
                        rng.integers(0, 2, n).astype(np.int8), np.arange(n))  # fmt: skip
    mask = m.weights > 0.5
    picked = m.select(mask)
    for name in ("weights", "means", "covs", "types", "birth_ids"):
        np.testing.assert_array_equal(getattr(picked, name), getattr(m, name)[mask])
        assert getattr(picked, name).base is None or not np.shares_memory(
            getattr(picked, name), getattr(m, name)
        )
        assert np.shares_memory(getattr(m.select(slice(2, 5)), name), getattr(m, name))
