import torch

from mtil.batch import ACTION, LENGTH, OBS, pad_trajectories
from mtil.losses import chunk_targets, masked_chunk_loss
from mtil.nn import BackboneConfig, EncoderConfig
from mtil.policy import MTILPolicy


def test_chunk_targets_repeat_last_and_mask():
    actions = torch.tensor([[[1.0], [2.0], [3.0], [0.0]]])  # length 3, one padded step
    lengths = torch.tensor([3])
    t, v = chunk_targets(actions, lengths, 3, "repeat_last")
    assert t[0, :, :, 0].tolist() == [[1, 2, 3], [2, 3, 3], [3, 3, 3], [3, 3, 3]]
    assert v[0].tolist() == [[True] * 3, [True] * 3, [True] * 3, [False] * 3]
    _, vm = chunk_targets(actions, lengths, 3, "mask")
    assert vm[0].tolist() == [[True] * 3, [True, True, False], [True, False, False], [False] * 3]


def test_padded_batch_loss_and_grads_equal_one_at_a_time():
    torch.manual_seed(0)
    bb = BackboneConfig(d_model=16, n_layers=2, d_state=8, headdim=8, chunk_size=4)
    p = MTILPolicy({"state": [3]}, 2, chunk_size=3, backbone=bb, encoder=EncoderConfig(lowdim_hidden=16))
    trajs = [{OBS: {"state": torch.randn(n, 3)}, ACTION: torch.randn(n, 2)} for n in (9, 4, 6)]

    def loss_of(batch, padding):
        pred, _ = p(batch[OBS])
        targets, valid = chunk_targets(batch[ACTION], batch[LENGTH], 3, padding)
        return masked_chunk_loss(pred, targets, valid)

    for padding in ("repeat_last", "mask"):
        p.zero_grad()
        loss, _ = loss_of(pad_trajectories(trajs), padding)
        loss.backward()
        g_batch = [q.grad.clone() for q in p.parameters()]
        p.zero_grad()
        total, count = 0.0, 0
        for tr in trajs:  # the sum over each trajectory, divided by the total count, is the batch loss
            l_i, n_i = loss_of(pad_trajectories([tr]), padding)
            (l_i * n_i).backward()
            total, count = total + float((l_i * n_i).detach()), count + int(n_i)
        assert abs(float(loss) - total / count) < 1e-5
        for g, q in zip(g_batch, p.parameters()):
            assert torch.allclose(g, q.grad / count, atol=1e-6)
