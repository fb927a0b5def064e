"""The MTIL policy: observation o_t -> x_t -> sequence backbone (history in h_t) -> action chunk a_{t:t+K-1}.

``forward`` runs whole trajectories in parallel (training); ``step`` runs one time step with the recurrent state
(control). Both compute the same function: ``unnormalize(forward(obs)[:, t]) == step(obs[:, t], state_t)``.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from mtil.nn.backbone import BackboneConfig, SequenceBackbone, build_backbone
from mtil.nn.encoders import EncoderConfig, ObservationEncoder, mlp
from mtil.nn.history import WindowedBackbone, at_steps, parse_history
from mtil.batch import check_observations
from mtil.normalize import Normalizer


class MTILPolicy(nn.Module):
    """MTIL (Zhou et al., RA-L 2025).

    Args:
        obs_spec: per-step shape of each observation key: (D,) vectors, (3, H, W) cameras.
        action_dim: A, the action size.
        chunk_size: K, actions predicted per step (ACT and the paper use 100 on ALOHA; smaller tasks need less).
        history: ``full`` (MTIL Full: the state runs through the whole trajectory) or ``window=k`` (each step sees
            observations t-k+1..t only; ``window=1`` is Markovian).
        backbone, encoder: component configs.
    """

    def __init__(
        self,
        obs_spec: Mapping[str, Sequence[int]],
        action_dim: int,
        chunk_size: int = 20,
        history: str = "full",
        backbone: BackboneConfig | None = None,
        encoder: EncoderConfig | None = None,
    ) -> None:
        super().__init__()
        if action_dim < 1 or chunk_size < 1:
            raise ValueError(f"MTILPolicy: action_dim={action_dim} and chunk_size={chunk_size} must be >= 1")
        bad = [k for k in obs_spec if not k or "." in k]
        if bad:
            raise ValueError(f"MTILPolicy: observation keys must be non-empty and contain no '.', got {bad}")
        backbone = backbone or BackboneConfig()
        encoder = encoder or EncoderConfig()
        # what it takes to rebuild this policy elsewhere (rollout worker processes)
        self.init_kwargs = dict(obs_spec=dict(obs_spec), action_dim=action_dim, chunk_size=chunk_size, history=history,
                                backbone=backbone, encoder=encoder)
        self.obs_spec = {k: tuple(int(d) for d in s) for k, s in obs_spec.items()}
        self.action_dim, self.chunk_size, self.history = action_dim, chunk_size, history
        self.window = parse_history(history)
        self.normalizer = Normalizer({k: s[0] for k, s in self.obs_spec.items() if len(s) == 1}, action_dim)
        self.encoder = ObservationEncoder(self.obs_spec, backbone.d_model, encoder)
        seq: SequenceBackbone = build_backbone(backbone)
        self.backbone = seq if self.window is None else WindowedBackbone(seq, self.window)
        self.head = mlp(backbone.d_model, backbone.d_model, chunk_size * action_dim, 2)

    # ------------------------------------------------------------------------------------------------ checks
    def check_obs(self, obs: Mapping[str, Tensor], lead_dims: int, cached: Collection[str] = ()) -> None:
        """Every key present with shape (*lead, *spec) (a camera in ``cached``: (*lead, feature_dim) features of
        its frozen backbone), and all keys sharing the same leading dims."""
        check_observations(self.obs_spec, obs, lead_dims, "MTILPolicy",
                           {k: (self.encoder.images[k].feature_dim,) for k in cached})

    # ------------------------------------------------------------------------------------------------- model
    def init_state(self, batch_size: int, device: torch.device | None = None) -> Any:
        return self.backbone.init_state(batch_size, device=device)

    def encode(self, obs: Mapping[str, Tensor], cached: Collection[str] = (), mask: Tensor | None = None) -> Tensor:
        """Raw observations (B, L, ...) -> x (B, L, d_model); ``mask``: the real steps (the only frames encoded)."""
        return self.encoder(self.normalizer.normalize_obs(obs), cached=cached, mask=mask)

    def forward(self, obs: Mapping[str, Tensor], state: Any = None, cached: Collection[str] = (),
                mask: Tensor | None = None, steps: Tensor | None = None) -> tuple[Tensor, Any]:
        """Whole trajectories.

        Args:
            obs: key -> (B, L, *obs_spec[key]) raw observations (images uint8 or [0, 1] float).
            state: backbone state before step 0 (None: start of a trajectory).
            cached: cameras given as their frozen backbone's features (B, L, feature_dim) instead of frames.
            mask: (B, L) True at real steps of a padded batch: the image backbones see only those frames (padded
                frames cost no compute and cannot reach a real step through batch statistics).
            steps: (B, S) the only steps whose chunks are wanted (a windowed history runs only their windows).

        Returns:
            chunks: (B, L, K, A) predicted action chunks in *normalised* action units (what the loss compares),
            (B, S, K, A) at ``steps``; the backbone state after the last step.
        """
        self.check_obs(obs, lead_dims=2, cached=cached)
        x = self.encode(obs, cached, mask)  # (B, L, d_model)
        if steps is not None and self.window is not None:
            h, state = self.backbone(x, state, steps=steps)  # (B, S, d_model)
        else:
            h, state = self.backbone(x, state)  # (B, L, d_model)
            if steps is not None:
                h = at_steps(h, steps)
        bsz, seqlen, _ = h.shape
        return self.head(h).view(bsz, seqlen, self.chunk_size, self.action_dim), state

    @torch.no_grad()
    def step(self, obs: Mapping[str, Tensor], state: Any, predict: bool = True) -> tuple[Tensor | None, Any]:
        """One control step.

        Args:
            obs: key -> (B, *obs_spec[key]) raw observation at the current time.
            state: from ``init_state`` at the start of an episode, then from the previous ``step``.
            predict: False: only advance the state (the history sees every observation), return no chunk.

        Returns:
            chunk: (B, K, A) actions for t..t+K-1 in environment units (None if not ``predict``); the new state.
        """
        self.check_obs(obs, lead_dims=1)
        x = self.encode({k: v[:, None] for k, v in obs.items()})[:, 0]  # (B, d_model)
        h, state = self.backbone.step(x, state)
        if not predict:
            return None, state
        chunk = self.head(h).view(-1, self.chunk_size, self.action_dim)
        return self.normalizer.unnormalize_action(chunk), state
