import pytest
import torch

from mtil.batch import ACTION, LENGTH, MASK, OBS, pad_trajectories
from mtil.losses import chunk_targets, masked_chunk_loss, sample_steps
from mtil.module import MTILModule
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


def test_sample_steps_are_distinct_real_steps_in_order():
    torch.manual_seed(0)
    mask = torch.arange(12)[None] < torch.tensor([12, 7, 3])[:, None]
    seen = torch.zeros(3, 12, dtype=torch.long)
    for _ in range(200):
        steps = sample_steps(mask, 5)
        assert steps.shape == (3, 5)
        assert (steps[:, 1:] > steps[:, :-1]).all()  # distinct, in order
        assert mask[0, steps[0]].all() and mask[1, steps[1]].all()
        assert mask[2, steps[2]].sum() == 3  # all 3 real steps, then 2 padded ones
        seen.scatter_add_(1, steps, torch.ones_like(steps))
    assert (seen[0] > 50).all() and (seen[1, :7] > 100).all()  # every real step is drawn (uniform: 83 and 143)
    assert (seen[1, 7:] == 0).all()
    assert sample_steps(mask, 50).shape == (3, 12)


@pytest.mark.parametrize("history", ["full", "window=4"])
def test_sampled_steps_train_on_the_chunks_of_those_steps(history):
    """The policy's chunks at ``steps`` are its whole-trajectory chunks there (a windowed history runs only those
    windows); the module's training loss is the masked loss at the steps it drew; validation takes every step."""
    torch.manual_seed(0)
    bb = {"d_model": 16, "n_layers": 2, "d_state": 8, "headdim": 8, "chunk_size": 4}
    m = MTILModule({"state": [3]}, 2, chunk_size=3, history=history, backbone=bb, encoder={"lowdim_hidden": 16},
                   sampled_steps=4)
    p = m.policy
    p.normalizer.set_stats({"state": {"mean": torch.zeros(3), "std": torch.ones(3)},
                            "action": {"mean": torch.zeros(2), "std": torch.ones(2)}})
    batch = pad_trajectories([{OBS: {"state": torch.randn(n, 3)}, ACTION: torch.randn(n, 2)} for n in (9, 3)])
    with torch.no_grad():
        whole, _ = p(batch[OBS])
        steps = torch.tensor([[0, 2, 5, 8], [0, 1, 2, 7]])
        at, _ = p(batch[OBS], steps=steps)
    rows = torch.arange(2)[:, None]
    assert at.shape == (2, 4, 3, 2) and torch.allclose(at, whole[rows, steps], atol=1e-5)

    m.train()
    torch.manual_seed(1)
    loss, count, pred, *_ = m.model_step(batch)
    torch.manual_seed(1)
    drawn = sample_steps(batch[MASK], 4)
    targets, valid = chunk_targets(batch[ACTION], batch[LENGTH], 3)
    expected, n = masked_chunk_loss(whole[rows, drawn], targets[rows, drawn], valid[rows, drawn])
    assert pred.shape == (2, 4, 3, 2) and int(count) == int(n) == (4 + 3) * 3
    assert torch.allclose(loss, expected, atol=1e-5)
    m.eval()
    loss_all, count_all, pred_all, *_ = m.model_step(batch)
    assert pred_all.shape == (2, 9, 3, 2) and int(count_all) == 12 * 3
    with pytest.raises(ValueError, match="sampled_steps"):
        MTILModule({"state": [3]}, 2, sampled_steps=0)
