"""FreqNavModel: backbone -> Frequency Token Router -> grounding queries -> DiT action head.

Images enter as uint8 HWC 224x224 front/down, stacked to 448x224 (front on top). Actions are
normalised per command to [-1, 1] over the ActionSpec range (inputs.ActionNormalizer); the flow is
learned in that space and samples are clipped to [-1, 1] before denormalising, so every prediction
lies inside the command range.

Training stages (``set_stage``), after the preprint's two-stage paradigm:
  * stage 1: backbone (tiny: all of it; Qwen: the LoRA adapters only) + router + grounding queries
    and heads, trained on the heatmap (+ grounded) losses; flow/stop losses are still computed for
    logging but do not backpropagate.
  * stage 2: perception frozen and run without autograd ("frozen VLM features"); only the DiT and the
    stop head train, on the flow + stop losses.
  * stage 0 (not in the preprint): everything trains jointly on the sum of all losses; the cheap
    option for a single CPU run.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flightapp.freqnav.backbones import make_backbone
from flightapp.freqnav.config import FreqNavConfig
from flightapp.freqnav.dit import ActionHead
from flightapp.freqnav.grounding import (
    GroundingQueries,
    heatmap_loss,
    heatmap_probs,
    mask_probs,
    target_mask_loss,
)
from flightapp.freqnav.inputs import ActionNormalizer, stack_views, to_tensors
from flightapp.freqnav.router import FrequencyTokenRouter, routing_information_loss


@dataclass
class Perception:
    q_states: Tensor  # (B, n_queries, H) float32
    bank: Tensor  # (B,)
    route_probs: Tensor | None
    heatmap_logits: Tensor  # (B, 16, 8)
    grounded_logit: Tensor  # (B,)
    mask_logits: Tensor | None  # (B, 16, 8) with the target-mask head
    grid_mask_logits: Tensor | None = None  # (B, 16, 8) with the grid target-mask head (training only)
    route_logits: Tensor | None = None  # (B, 6) the router's noise-free logits; None unrouted
    category_logits: Tensor | None = None  # (B, 16, 8, C) with the category head (training only)

    def grounded_prob(self, source: str) -> Tensor:
        """(B,) the SEARCH->REACH signal: the grounded head's, or the mask head's peak, probability."""
        if source == "mask" and self.mask_logits is not None:
            return mask_probs(self.mask_logits).flatten(1).max(-1).values
        return torch.sigmoid(self.grounded_logit)


@dataclass
class Prediction:
    actions: Tensor  # (B, K, 3) physical <dx m, dz m, dyaw rad>, inside the ActionSpec range
    stop_prob: Tensor  # (B,)
    bank: Tensor  # (B,) chosen bank index (router.BANK_NAMES), -1 unrouted
    heatmap: Tensor  # (B, 16, 8) probabilities
    grounded_prob: Tensor  # (B,)
    target_mask: Tensor | None = None  # (B, 16, 8) calibrated per-cell probabilities, with the mask head

    def __iter__(self):  # (actions, stop_prob, bank, heatmap) unpacking, as the API promises
        return iter((self.actions, self.stop_prob, self.bank, self.heatmap))


def category_loss(logits: Tensor, labels: Tensor, valid: Tensor) -> Tensor:
    """Softmax cross-entropy on the cells that show exactly one category, over the samples with pair
    labels (0 when no cell qualifies).

    A softmax over the object cells must name the category; a per-class binary loss over every cell
    would let the many empty cells outweigh the few object cells and learn next to nothing.
    """
    single = (labels.sum(-1) == 1) & valid[:, None, None]
    if not bool(single.any()):
        return logits.sum() * 0
    return F.cross_entropy(logits[single], labels[single].argmax(-1))


class FreqNavModel(nn.Module):
    def __init__(self, config: FreqNavConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = make_backbone(config)
        h = self.backbone.hidden
        self.router = FrequencyTokenRouter(config, self.backbone.text_dim)
        self.grounding = GroundingQueries(config, h, self.backbone.embed_scale)
        self.action_head = ActionHead(config, h)
        self.grid_mask_head = nn.Linear(h, 1) if config.grid_mask_weight > 0 else None
        self.grid_mask_query = nn.Parameter(torch.zeros(h)) if config.grid_mask_to_queries else None
        self.category_head = nn.Linear(h, len(config.category_classes)) if config.category_weight > 0 else None
        self.normalizer = ActionNormalizer(config)
        self.stage = 0
        self.set_stage(0)

    @property
    def device(self) -> torch.device:
        return self.action_head.x_in.weight.device

    # parameters & stages ---------------------------------------------------------------------
    def num_parameters(self, trainable_only: bool = False) -> int:
        """Parameters in this module tree (the frozen MiniLM is not part of it)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def perception_parameters(self) -> list[nn.Parameter]:
        extra = list(self.grid_mask_head.parameters()) if self.grid_mask_head is not None else []
        extra += [self.grid_mask_query] if self.grid_mask_query is not None else []
        extra += list(self.category_head.parameters()) if self.category_head is not None else []
        return [*self.backbone.perception_parameters(), *self.router.parameters(), *self.grounding.parameters(),
                *extra]

    def set_stage(self, stage: int) -> FreqNavModel:
        """0 = joint, 1 = perception (backbone/LoRA + router + grounding), 2 = DiT + stop head."""
        if stage not in (0, 1, 2):
            raise ValueError(f"stage must be 0, 1 or 2, got {stage}")
        self.stage = stage
        for p in self.parameters():
            p.requires_grad_(False)
        if stage in (0, 1):
            for p in self.perception_parameters():
                p.requires_grad_(True)
        if stage in (0, 2):
            for p in self.action_head.parameters():
                p.requires_grad_(True)
        return self

    # forward pieces --------------------------------------------------------------------------
    def perceive(self, batch: Mapping[str, Any], stochastic: bool | None = None) -> Perception:
        """Vision -> router -> sequence -> query states and the grounding heads."""
        stacked = stack_views(batch["front"], batch["down"])
        text = self.backbone.encode_text(batch["instruction"], batch.get("state"))
        front, down = self.backbone.encode_vision(stacked, text)
        routed = self.router(front, down, text.pooled, stochastic=stochastic)
        queries = self.grounding.embeddings(stacked.shape[0])
        grid_mask = None
        if self.grid_mask_head is not None:
            grid_mask = self.grid_mask_head(torch.cat([front, down], dim=1)).squeeze(-1).float()  # front rows on top
            if self.grid_mask_query is not None:  # query k sits on cell k of the same 16 x 8 grid
                queries = queries + grid_mask.flatten(1)[..., None].to(queries.dtype) * self.grid_mask_query
        category = None
        if self.category_head is not None:  # (B, 16, 8, C), front rows on top
            category = self.category_head(torch.cat([front, down], dim=1)).float()
        q = self.backbone.forward_sequence(routed.tokens, text, queries).float()
        return Perception(q, routed.bank, routed.probs, self.grounding.heatmap_logits(q),
                          self.grounding.grounded_logit(q), self.grounding.mask_logits(q), grid_mask, routed.logits,
                          category)

    def _actions_normalised(self, batch: Mapping[str, Any]) -> Tensor:
        a = batch["action"]
        a = a[:, None] if a.ndim == 2 else a
        if a.shape[1] != self.config.chunk:
            raise ValueError(f"action chunk {a.shape[1]} != config.chunk {self.config.chunk}")
        return self.normalizer.normalize(a.float())

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """Training losses; `forward` so a DistributedDataParallel wrapper can hook its gradient sync."""
        return self.forward_train(batch)

    def forward_train(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """Losses {flow, stop, heatmap, grounded, total}; ``total`` holds only this stage's losses."""
        cfg = self.config
        batch = to_tensors(batch, self.device)
        with torch.no_grad() if self.stage == 2 else contextlib.nullcontext():
            per = self.perceive(batch)
            zero = per.q_states.sum() * 0
            hm = heatmap_loss(per.heatmap_logits, batch["heatmap"]) if "heatmap" in batch else zero
            if "target_visible" in batch:
                gr = F.binary_cross_entropy_with_logits(per.grounded_logit, batch["target_visible"].float())
            else:
                gr = zero
            mk = gm = ri = ct = zero
            if per.mask_logits is not None and "target_mask" in batch:
                mk = target_mask_loss(per.mask_logits, batch["target_mask"], batch["has_mask"] > 0.5)
            if per.grid_mask_logits is not None and "target_mask" in batch:
                gm = target_mask_loss(per.grid_mask_logits, batch["target_mask"], batch["has_mask"] > 0.5)
            if per.category_logits is not None and "category_cells" in batch:
                ct = category_loss(per.category_logits, batch["category_cells"], batch["has_pairs"] > 0.5)
            route_info = per.route_logits is not None and cfg.route_info_weight > 0
            if route_info:
                ri = routing_information_loss(per.route_logits, cfg.gumbel_tau)
        with torch.no_grad() if self.stage == 1 else contextlib.nullcontext():
            # the context projection belongs to the action head, so it trains in stages 0 and 2
            ctx = self.action_head.context(per.q_states, batch["state"], batch["history"])
            # absent-target negatives (ShardDataset) have no expert action for the named target
            keep = batch["negative"] < 0.5 if "negative" in batch else None
            flow = self.action_head.loss(ctx, self._actions_normalised(batch), keep)
            pos_w = torch.tensor(cfg.stop_pos_weight, device=ctx.device)
            stop = F.binary_cross_entropy_with_logits(self.action_head.stop_logit(ctx), batch["stop"].float(),
                                                      pos_weight=pos_w)
        perception = (cfg.heatmap_weight * hm + cfg.grounded_weight * gr + cfg.target_mask_weight * mk
                      + cfg.grid_mask_weight * gm + cfg.route_info_weight * ri + cfg.category_weight * ct)
        control = cfg.flow_weight * flow + cfg.stop_weight * stop
        total = {0: perception + control, 1: perception, 2: control}[self.stage]
        out = {"flow": flow, "stop": stop, "heatmap": hm, "grounded": gr, "total": total}
        if per.mask_logits is not None:
            out["target_mask"] = mk
        if per.grid_mask_logits is not None:
            out["grid_mask"] = gm
        if per.category_logits is not None:
            out["category"] = ct
        if route_info:
            out["route_info"] = ri
        if per.route_probs is not None:
            out["bank_entropy"] = -(per.route_probs * per.route_probs.clamp_min(1e-9).log()).sum(-1).mean().detach()
        return out

    @torch.no_grad()
    def predict(self, batch: Mapping[str, Any], steps: int | None = None,
                generator: torch.Generator | None = None) -> Prediction:
        """Inference: argmax routing (no Gumbel noise), Euler-sampled actions, stop prob, heatmap."""
        batch = to_tensors(batch, self.device)
        per = self.perceive(batch, stochastic=False)
        ctx = self.action_head.context(per.q_states, batch["state"], batch["history"])
        a = self.action_head.sample(ctx, steps, generator)
        # The stop head trains with pos_weight w against the ~1-in-50 stop imbalance, which inflates its
        # odds by w; shifting the logit by log w gives back a calibrated probability for the 0.5 threshold.
        stop_logit = self.action_head.stop_logit(ctx) - math.log(max(self.config.stop_pos_weight, 1.0))
        return Prediction(self.normalizer.denormalize(a.float()), torch.sigmoid(stop_logit),
                          per.bank, heatmap_probs(per.heatmap_logits), per.grounded_prob(self.config.grounded_source),
                          None if per.mask_logits is None else mask_probs(per.mask_logits))

    def extra_weight_exclusions(self) -> set[str]:
        """State-dict keys a checkpoint leaves out: a pretrained Qwen's base weights (they load from qwen_path)."""
        if self.config.backbone == "qwen2.5-vl" and self.config.qwen_path:
            return self.backbone.base_weight_names("backbone.")
        return set()
