"""Lightning modules that train a policy on whole padded trajectories (no truncated back-propagation).

``PolicyModule`` owns the loss, the optimiser, the metrics and the logging for any policy with the interface of
``mtil.policy.MTILPolicy`` (``forward(obs) -> ((B, L, K, A) normalised chunks, state)``, ``normalizer``,
``chunk_size``, ``action_dim``, ``step``); ``MTILModule`` is that module with an ``MTILPolicy`` built from its arguments (what the
configs name). Each batch is the policy's parallel pass over B full trajectories; chunk targets are built per step
and the loss averages over valid (step, chunk offset) pairs only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import lightning as L
import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric, MeanSquaredError, MeanAbsoluteError

from mtil import rng
from mtil.batch import ACTION, LENGTH, MASK, OBS
from mtil.checkpoints import plain
from mtil.losses import ChunkPadding, chunk_targets, masked_chunk_loss, sample_steps
from mtil.nn.backbone import BackboneConfig
from mtil.nn.encoders import EncoderConfig
from mtil.nn.history import at_steps
from mtil.policy import MTILPolicy

MODULE_KEY = "mtil_module"  # checkpoint entry naming the LightningModule class that wrote it


class PolicyModule(L.LightningModule):
    """
    Args:
        policy: the network (see the module docstring for the interface it needs).
        loss: ``mse`` (the paper) or ``l1`` (ACT).
        chunk_padding: ``repeat_last`` (the paper: targets past the end repeat the last action) or ``mask`` (ACT).
        lr, weight_decay, betas: AdamW; norms, biases and the SSM's A_log, dt_bias, D get no weight decay.
        warmup_steps: linear warm-up from 0.
        schedule_steps: length of the cosine decay; None uses the trainer's estimate of the total steps.
        min_lr_ratio: the cosine's floor as a fraction of ``lr``.
        cached_features: cameras whose frozen-backbone features the data module serves instead of frames
            (linked from ``data.cached_features``); the module asks the data module to compute them at set-up.

    ``inference_settings`` names the arguments that change only how the trained network is queried at control time,
    never its weights: what ``python -m mtil evaluate --policy_set key=value`` may change on a checkpoint.
    """

    inference_settings: tuple[str, ...] = ()

    def __init__(
        self,
        policy: nn.Module,
        loss: Literal["mse", "l1"] = "mse",
        chunk_padding: ChunkPadding = "repeat_last",
        lr: float = 3e-4,
        weight_decay: float = 0.01,
        betas: tuple[float, float] = (0.9, 0.95),
        warmup_steps: int = 100,
        schedule_steps: int | None = None,
        min_lr_ratio: float = 0.1,
        cached_features: list[str] | None = None,
    ) -> None:
        super().__init__()
        if loss not in ("mse", "l1"):
            raise ValueError(f"loss must be 'mse' or 'l1', got {loss!r}")
        if chunk_padding not in ("repeat_last", "mask"):
            raise ValueError(f"chunk_padding must be 'repeat_last' or 'mask', got {chunk_padding!r}")
        self.policy = policy
        self.loss_kind, self.chunk_padding = loss, chunk_padding
        self.lr, self.weight_decay, self.betas = lr, weight_decay, tuple(betas)
        self.warmup_steps, self.schedule_steps, self.min_lr_ratio = warmup_steps, schedule_steps, min_lr_ratio
        self.cached_features = list(cached_features or [])
        self.val_loss = MeanMetric()
        self.test_loss = MeanMetric()
        self.val_mse = MeanSquaredError(num_outputs=policy.action_dim)
        self.val_mae = MeanAbsoluteError(num_outputs=policy.action_dim)
        # extra training-loss terms f(policy) -> scalar, e.g. the EWC penalty of the lifelong protocol
        self.regularizers: list[Callable[[torch.nn.Module], Tensor]] = []
        self._resumed_rng: dict[str, Any] | None = None  # restored at the first training epoch after a resume

    # ---------------------------------------------------------------------------------------------- set-up
    def setup(self, stage: str) -> None:
        """Take the normalisation statistics from the data module unless they came with a checkpoint."""
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        stats = getattr(dm, "stats", None)
        if not bool(self.policy.normalizer.initialized) and stats is not None:
            self.policy.normalizer.set_stats(stats)
        if self.cached_features:  # frozen camera features computed once by this policy's encoder
            dm.attach_feature_cache(self.policy.encoder, device=self.trainer.strategy.root_device)

    # ------------------------------------------------------------------------------------------------- loss
    def model_step(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Returns (loss, count, predictions, normalised targets, valid mask), at every step or at the steps
        ``loss_steps`` draws ((B, S) instead of (B, L))."""
        steps = self.loss_steps(batch)
        where = {} if steps is None else {"steps": steps}
        pred, _ = self.policy(batch[OBS], cached=self.cached_features, mask=batch[MASK], **where)  # (B, L or S, K, A)
        actions = self.policy.normalizer.normalize_action(batch[ACTION])
        targets, valid = chunk_targets(actions, batch[LENGTH], self.policy.chunk_size, self.chunk_padding)
        if steps is not None:
            targets, valid = at_steps(targets, steps), at_steps(valid, steps)
        loss, count = masked_chunk_loss(pred, targets, valid, self.loss_kind)
        return loss, count, pred, targets, valid

    def loss_steps(self, batch: dict[str, Any]) -> Tensor | None:
        """(B, S) steps of each trajectory the loss is taken at, or None: every step."""
        return None

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        loss, count, *_ = self.model_step(batch)
        if not torch.isfinite(loss):
            inputs_ok = all(bool(torch.isfinite(v.float()).all()) for v in [*batch[OBS].values(), batch[ACTION]])
            raise FloatingPointError(
                f"non-finite training loss ({float(loss.detach())}) at epoch {self.current_epoch}, global step {self.global_step}, "
                f"batch {batch_idx}; the batch's inputs are {'finite' if inputs_ok else 'NOT finite (check the data)'}. "
                "Training stopped; checkpoints and the MLflow run written so far are kept. "
                "Try a lower model.lr or trainer.gradient_clip_val."
            )
        bsz = batch[LENGTH].numel()
        if self.regularizers:
            penalty = torch.stack([r(self.trained).to(loss.device) for r in self.regularizers]).sum()
            self.log("train/regularizer", penalty, on_step=True, on_epoch=True, batch_size=bsz, sync_dist=True)
            self.log("train/imitation_loss", loss, on_step=False, on_epoch=True, batch_size=bsz, sync_dist=True)
            loss = loss + penalty
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=bsz, sync_dist=True)
        self.log("train/valid_pairs", count.float(), on_step=True, on_epoch=False, batch_size=bsz)
        if self._trainer is not None and self.trainer.optimizers:  # the rate this step used, for charts by step or epoch
            self.log("lr", self.trainer.optimizers[0].param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=bsz)
        mask = batch[MASK]
        self.log("train/padding_fraction", 1.0 - mask.sum() / mask.numel(), on_step=False, on_epoch=True, batch_size=bsz,
                 sync_dist=True)
        return loss

    @property
    def trained(self) -> nn.Module:
        """The network the optimiser trains (the policy itself; Diffusion Policy's module trains a model of which
        the policy is the moving average)."""
        return self.policy

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        loss, count, pred, targets, valid = self.model_step(batch)
        self.val_loss.update(loss, weight=count)
        if pred is None:  # a loss without action predictions (Diffusion Policy's noise MSE)
            return
        self._val_actions = True
        unnorm = self.policy.normalizer.unnormalize_action
        self.val_mse.update(unnorm(pred[valid]), unnorm(targets[valid]))
        self.val_mae.update(unnorm(pred[valid]), unnorm(targets[valid]))

    def on_validation_epoch_end(self) -> None:
        val_loss = self.val_loss.compute()
        if not torch.isfinite(val_loss):
            raise FloatingPointError(
                f"val/loss is {float(val_loss)} at epoch {self.current_epoch}, global step {self.global_step}: "
                "the model diverged or the validation data hold non-finite values. Training stopped; checkpoints and "
                "the MLflow run written so far are kept."
            )
        self.log("val/loss", val_loss, prog_bar=True, sync_dist=True)
        if getattr(self, "_val_actions", False):
            mse, mae = self.val_mse.compute(), self.val_mae.compute()
            self.log("val/action_mse", mse.mean(), sync_dist=True)
            self.log("val/action_mae", mae.mean(), sync_dist=True)
            for i in range(mse.numel()):
                self.log(f"val/action_mse/dim{i}", mse[i], sync_dist=True)
                self.log(f"val/action_mae/dim{i}", mae[i], sync_dist=True)
        self._val_actions = False
        for m in (self.val_loss, self.val_mse, self.val_mae):
            m.reset()

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        loss, count, *_ = self.model_step(batch)
        self.test_loss.update(loss, weight=count)  # weighted by valid (step, offset) pairs, as val/loss

    def on_test_epoch_end(self) -> None:
        self.log("test/loss", self.test_loss.compute(), sync_dist=True)
        self.test_loss.reset()

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        """Action chunks (B, L, K, A) in environment units."""
        pred, _ = self.policy(batch[OBS], cached=self.cached_features, mask=batch[MASK])
        return self.policy.normalizer.unnormalize_action(pred)

    # ------------------------------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Configs as plain data (the file loads with ``weights_only=True``) and the RNG states (exact resume)."""
        if "hyper_parameters" in checkpoint:
            checkpoint["hyper_parameters"] = plain(dict(checkpoint["hyper_parameters"]))
        checkpoint["rng_states"] = rng.capture()
        checkpoint[MODULE_KEY] = f"{type(self).__module__}.{type(self).__qualname__}"  # which module to rebuild

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._resumed_rng = checkpoint.get("rng_states")

    def on_train_epoch_start(self) -> None:
        """First epoch after a resume: the RNG states as they were when the checkpoint was written, then a fresh
        loader iterator. Lightning made the resumed epoch's iterator before the checkpoint was restored (while
        the sampler was still at epoch 0; loader workers prefetch at once) and makes none at that epoch's start,
        where an uninterrupted run makes one (drawing its worker seed from the RNG): making it here, after the
        RNG restore, gives the resumed epoch the same batches, worker seeds and dropout as the uninterrupted one."""
        if self._resumed_rng is None:
            return
        rng.restore(self._resumed_rng)
        self._resumed_rng = None
        fetcher = getattr(self.trainer.fit_loop, "_data_fetcher", None)
        if fetcher is not None:
            iter(fetcher)

    # ------------------------------------------------------------------------------------------ optimiser
    def configure_optimizers(self) -> dict[str, Any]:
        decay, no_decay = [], []
        for name, p in self.trained.named_parameters():
            if not p.requires_grad:
                continue
            skip = p.ndim < 2 or getattr(p, "_no_weight_decay", False)
            (no_decay if skip else decay).append(p)
        opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": self.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=self.lr, betas=self.betas,
        )
        total = self.schedule_steps or max(int(self.trainer.estimated_stepping_batches), 1)
        warmup, floor = self.warmup_steps, self.min_lr_ratio

        def lr_lambda(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = min((step - warmup) / max(total - warmup, 1), 1.0)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "name": "lr"}}


class MTILModule(PolicyModule):
    """``PolicyModule`` training an ``MTILPolicy``.

    Args:
        obs_spec, action_dim: linked from the data module (``data.obs_spec``, ``data.action_dim``).
        chunk_size, history, backbone, encoder: the policy (see ``MTILPolicy``).
        sampled_steps: train on this many steps of each trajectory, drawn afresh at random among its real steps
            for every batch (validation and test take every step). A ``window=k`` history then runs only those
            steps' windows: k tokens each, so every step costs k times a full history's. None: every step (the
            paper). With a full history the whole trajectory still runs; only the loss is sampled.
        training: ``PolicyModule``'s arguments (loss, chunk_padding, lr, weight_decay, betas, warmup_steps,
            schedule_steps, min_lr_ratio, cached_features).
    """

    def __init__(
        self,
        obs_spec: dict[str, list[int]],
        action_dim: int,
        chunk_size: int = 20,
        history: str = "full",
        backbone: BackboneConfig = BackboneConfig(),  # noqa: B008 - a frozen-by-convention config, never mutated
        encoder: EncoderConfig = EncoderConfig(),  # noqa: B008
        sampled_steps: int | None = None,
        **training: Any,
    ) -> None:
        if sampled_steps is not None and sampled_steps < 1:
            raise ValueError(f"model.sampled_steps must be >= 1 (or null: every step), got {sampled_steps}")
        # configs come back as plain dicts when a module is rebuilt from a checkpoint's hyper-parameters; one
        # written before ``norm`` existed trained its backbone's batch norms as they were
        backbone = BackboneConfig(**backbone) if isinstance(backbone, dict) else backbone
        encoder = EncoderConfig(**{"norm": "batch", **encoder}) if isinstance(encoder, dict) else encoder
        # the training arguments (loss, lr, ...) are PolicyModule's; the CLI reads them through **training
        super().__init__(MTILPolicy(obs_spec, action_dim, chunk_size, history, backbone, encoder), **training)
        self.sampled_steps = sampled_steps
        self.save_hyperparameters()

    def loss_steps(self, batch: dict[str, Any]) -> Tensor | None:
        if self.sampled_steps is None or not self.training:
            return None
        return sample_steps(batch[MASK], self.sampled_steps)
