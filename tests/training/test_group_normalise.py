"""The transitions' M-step normalisation within groups, against a loop over the groups."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmm2torch.training.stats import _group_normalise, _group_normalise_many


def _loop_oracle(counts, group, n_groups, extra, old, old_extra, min_count):
    """One group at a time: a group whose total (with its extra) is zero or below min_count
    keeps its old values; kept groups with an allowed entry (old > 0) are counted."""
    new, new_extra, kept = old.copy(), None if extra is None else old_extra.copy(), 0
    for g in range(n_groups):
        idx = np.flatnonzero(group == g)
        tot = counts[idx].sum() + (0.0 if extra is None else extra[g])
        if tot <= 0 or tot < min_count:
            kept += int(old[idx].sum() > 0)
            continue
        new[idx] = counts[idx] / tot
        if extra is not None:
            new_extra[g] = extra[g] / tot
    return new, new_extra, kept


@pytest.mark.parametrize("with_extra", [False, True])
@pytest.mark.parametrize("min_count", [0.0, 1.5])
def test_group_normalise_equals_the_loop_and_the_batched_rows(with_extra, min_count):
    rng = np.random.default_rng(7)
    n_groups, K, G = 5, 17, 4
    group = np.sort(rng.integers(0, n_groups, K))
    group[:n_groups] = np.arange(n_groups)  # every group holds an entry
    counts = rng.gamma(0.5, 1.0, (G, K)) * (rng.random((G, K)) > 0.3)
    counts[0, group == 2] = 0.0  # a group without counts keeps its old values
    old = rng.random((G, K)) * (rng.random((G, K)) > 0.2)
    old[:, group == 4] = 0.0  # a group with no allowed entry is not counted as kept
    extra = rng.gamma(0.5, 1.0, (G, n_groups)) if with_extra else None
    old_extra = rng.random((G, n_groups)) if with_extra else None
    t = torch.from_numpy
    gt = t(group)
    many = _group_normalise_many(
        t(counts),
        gt,
        n_groups,
        None if extra is None else t(extra),
        t(old),
        None if old_extra is None else t(old_extra),
        min_count,
    )
    for r in range(G):
        e_r = None if extra is None else extra[r]
        oe_r = None if old_extra is None else old_extra[r]
        want = _loop_oracle(counts[r], group, n_groups, e_r, old[r], oe_r, min_count)
        one = _group_normalise(
            t(counts[r]),
            gt,
            n_groups,
            None if e_r is None else t(e_r),
            t(old[r]),
            None if oe_r is None else t(oe_r),
            min_count,
        )
        np.testing.assert_allclose(one[0].numpy(), want[0], rtol=1e-14, atol=0)
        assert int(one[2]) == want[2] and one[2].dim() == 0
        torch.testing.assert_close(one[0], many[0][r], rtol=0, atol=0)
        assert int(many[2][r]) == want[2]
        if with_extra:
            np.testing.assert_allclose(one[1].numpy(), want[1], rtol=1e-14, atol=0)
            torch.testing.assert_close(one[1], many[1][r], rtol=0, atol=0)
        else:
            assert one[1] is None and many[1] is None
