import math

import pytest
import torch

from mtil.aggregation import ActionAggregator


def test_temporal_ensembling_hand_computed():
    agg = ActionAggregator(chunk_size=3, m=0.5)
    c0 = torch.tensor([[[1.0], [2.0], [3.0]]])  # predicted at t=0 for t=0,1,2
    c1 = torch.tensor([[[10.0], [20.0], [30.0]]])  # at t=1 for t=1,2,3
    c2 = torch.tensor([[[100.0], [200.0], [300.0]]])  # at t=2 for t=2,3,4
    assert agg(c0).item() == pytest.approx(1.0)
    w0, w1, w2 = 1.0, math.exp(-0.5), math.exp(-1.0)  # i = 0 is the oldest prediction
    assert agg(c1).item() == pytest.approx((w0 * 2 + w1 * 10) / (w0 + w1))
    assert agg(c2).item() == pytest.approx((w0 * 3 + w1 * 20 + w2 * 100) / (w0 + w1 + w2))
    c3 = torch.tensor([[[0.0], [0.0], [0.0]]])
    # at t=3 the t=0 chunk has expired: c1[2]=30, c2[1]=200, c3[0]=0
    assert agg(c3).item() == pytest.approx((w0 * 30 + w1 * 200 + w2 * 0) / (w0 + w1 + w2))


def test_chunk_execution_queries_every_n():
    agg = ActionAggregator(chunk_size=4, mode="chunk", query_every=2)
    chunk = torch.arange(4.0).view(1, 4, 1)
    out = []
    for t in range(4):
        q = agg.needs_query()
        assert q == (t % 2 == 0)
        out.append(agg(chunk + 10 * t if q else None).item())
    assert out == [0.0, 1.0, 20.0, 21.0]


def test_missing_chunk_is_an_error():
    agg = ActionAggregator(chunk_size=2)
    with pytest.raises(ValueError, match="needs a new chunk"):
        agg(None)
