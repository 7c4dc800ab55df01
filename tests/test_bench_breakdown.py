"""The benchmark's stage breakdown measures the path the public calls take: each stage runs,
and the lane kernel's outputs, assembled as the library assembles them, equal the public call's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmm2torch import HMM2, GaussianMixture, kernels
from hmm2torch.bench.breakdown import STAGES, hmm2torch_stages
from hmm2torch.bench.models import random_hmm2, sample

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="the breakdown covers the numba path")


def _model_and_batch(structure: str, batch: int = 40, length: int = 9):
    bm = random_hmm2(3, 2, structure, seed=3)
    x, lengths, _ = sample(bm, batch, length, seed=4, mixed_lengths=True)
    lengths[:3] = [1, 2, length]
    f32 = dict(dtype=torch.float32)
    em = GaussianMixture.from_params(
        torch.ones(3, 1, **f32), torch.tensor(bm.means[:, None], **f32), torch.tensor(bm.covs[:, None], **f32)
    )
    hm = HMM2.from_params(
        torch.tensor(bm.start, **f32), torch.tensor(bm.trans1, **f32), torch.tensor(bm.trans2, **f32), em, end="free"
    )
    x = torch.tensor(x, **f32)
    for b, n in enumerate(lengths):  # padding beyond each length, as a caller would pass it
        x[b, n:] = 0.0
    return hm.eval(), x, torch.tensor(lengths, dtype=torch.long)


@pytest.mark.parametrize("structure", ["ergodic", "left_right"])
def test_the_stages_reassemble_the_public_calls(structure):
    hm, x, lengths = _model_and_batch(structure)
    for op in ("forward", "posteriors", "viterbi", "E-step"):
        st = hmm2torch_stages(hm, x, lengths, op)
        assert list(st.stages) == [k for k in STAGES if k in st.stages]
        assert {"densities", "tables", "kernel", "layout", "outputs"} <= set(st.stages)
        assert ("exact" in st.stages) == (st.meta["flagged"] > 0)
        for f in st.stages.values():
            f()
        want = st.total()
        got = st.stages["outputs"]()
        if op == "forward":
            torch.testing.assert_close(got[0], want, rtol=0, atol=0)
        elif op == "viterbi":
            torch.testing.assert_close(got[1], want.log_prob, rtol=0, atol=0)
        elif op == "posteriors":
            for name in ("log_lik", "state_posteriors", "pair_posteriors", "triple_counts", "trans1_counts"):
                torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=0)
        else:
            half = st.stages["forward half"]()  # per lane, in the length order
            order = torch.argsort(lengths, stable=True).numpy()
            ll = want.log_lik.numpy()
            np.testing.assert_array_equal(half[: len(order)].astype(ll.dtype), ll[order])
            fields = ("log_lik", "state_posteriors", "start_counts", "trans1_counts", "triple_counts")
            fields += ("end1_counts", "end2_counts")
            for g, name in zip(got, fields, strict=True):
                torch.testing.assert_close(g, getattr(want, name), rtol=0, atol=0)


def test_the_layout_alone_matches_the_kernels_chunks():
    hm, x, lengths = _model_and_batch("ergodic")
    st = hmm2torch_stages(hm, x, lengths, "forward")
    keep = st.stages["layout"]()
    assert np.isfinite(keep) and keep > 0.0  # sum of each chunk's first exp ratio (each in (0, 1])


def test_refuses_what_it_does_not_cover():
    hm, x, lengths = _model_and_batch("ergodic")
    with pytest.raises(ValueError, match="op"):
        hmm2torch_stages(hm, x, lengths, "backward")
    with pytest.raises(ValueError, match="x:"):
        hmm2torch_stages(hm, x[:4], lengths[:4], "forward")
