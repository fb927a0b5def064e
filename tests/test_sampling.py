import numpy as np

from datamodules.sampling import TrajectoryBatchSampler, padding_fraction


def epoch(sampler, e):
    sampler.set_epoch(e)
    return list(sampler)


def test_every_trajectory_once_per_epoch_and_reproducible():
    lengths = np.random.default_rng(0).integers(10, 1000, 203).tolist()
    for lens in (None, lengths):
        s = TrajectoryBatchSampler(203, 8, seed=3, lengths=lens)
        b0, b1 = epoch(s, 0), epoch(s, 1)
        assert sorted(i for b in b0 for i in b) == list(range(203)) and len(b0) == len(s)
        assert b0 == epoch(TrajectoryBatchSampler(203, 8, seed=3, lengths=lens), 0)  # depends on (seed, epoch) only
        assert b0 != b1


def test_bucketing_cuts_padding():
    lengths = np.random.default_rng(1).integers(50, 1100, 400).tolist()  # like Robomimic mh / LIBERO
    plain = padding_fraction(lengths, epoch(TrajectoryBatchSampler(400, 16, lengths=None), 0))
    bucketed = padding_fraction(lengths, epoch(TrajectoryBatchSampler(400, 16, lengths=lengths), 0))
    assert plain > 0.3 and bucketed < 0.1
