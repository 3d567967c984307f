"""FreqNav configuration: one dataclass, two presets, JSON round trip.

Field names follow the preprint (Sec. 3): ``n_visual_tokens`` routed tokens of which
``n_bank_tokens`` come from the chosen frequency bank, ``n_queries`` grounding queries on a
``query_rows`` x ``query_cols`` grid, a DiT flow-matching head with ``euler_steps`` at inference.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from mission.action import DEFAULT_ACTION_SPEC

GRID = 8  # merged-patch grid per view (224 px / 14 px / 2)
VIEW_PX = 224  # each view is 224 x 224 before stacking


def _core_crop(n_core: int) -> tuple[int, int]:
    """Most nearly square (rows, cols) low-frequency crop with rows * cols == n_core, both <= 8."""
    best: tuple[int, int] | None = None
    for rows in range(1, GRID + 1):
        if n_core % rows == 0 and n_core // rows <= GRID and rows <= n_core // rows:
            best = (rows, n_core // rows)  # the last hit is the squarest (rows grows, cols shrinks)
    if best is None:
        raise ValueError(f"a {n_core}-token core does not fit an 8x8 coefficient grid as a rectangle")
    return best


@dataclass
class FreqNavConfig:
    """Everything that fixes the model's shapes and its training losses."""

    backbone: Literal["tiny", "qwen2.5-vl"] = "tiny"
    hidden: int = 128  # backbone width H (Qwen: the LM hidden size, set from the checkpoint)

    # tiny backbone
    vision_input_px: int = 224  # each view is resized to this first when smaller (224 = no resize)
    vision_channels: tuple[int, ...] = (32, 64)  # patchify conv width, then stride-2 stages to H at 8x8
    seq_layers: int = 3
    seq_heads: int = 4
    seq_ff: int = 256
    text_max_tokens: int = 16  # instruction tokens kept (targets are short descriptions)
    text_dim: int = 384  # all-MiniLM-L6-v2 width
    # FiLM the vision stages on the instruction (backbones.TextFiLM). Without it the small from-scratch
    # model grounds the category but not the colour: `flightapp probe` scores the named object and a
    # same-category object of another colour alike.
    film: bool = False
    # Not in the preprint: add a learned projection of the named colour's RGB from a general colour
    # lexicon (flightapp/lexicon/colours.py) to every instruction token; tiny backbone only
    colour_lexicon: bool = False
    # Not in the preprint: the same for the named noun's typical size from a general size lexicon
    # (flightapp/lexicon/sizes.py); tiny backbone only
    size_lexicon: bool = False
    # ... and that projection also reads log altitude (state[0]), so the named size can be put into
    # pixels: a plain box's metres-per-pixel scale with altitude, which nothing else in the backbone sees
    size_altitude: bool = False
    # Not in the preprint: a residual self-attention block over each view's 8 x 8 cells after the CNN.
    # The CNN's receptive field is about 105 px, so a cell cannot see the whole of a bus (112 px long
    # at 12 m up) nor tell it from a truck (79 px) by extent; attention lets every cell see the others.
    # Its output projection starts at zero (identity), so it can be added to a trained checkpoint.
    grid_attention: bool = False
    # Not in the preprint: a second look at the down view, magnified about its centre so that the
    # named noun's typical length (size lexicon) at the current altitude spans size_view_px pixels.
    # A small CNN reads it; its features, warped back onto the 8 x 8 grid, are added to the down
    # view's cells through a zero-initialised projection (so it can be added to a trained checkpoint).
    # In that view the named thing is always the same size, so "this blob is the named size" is one
    # pattern to learn for every noun, including one never flown to (the tiny CNN's failures are
    # same-colour objects of another size, which in the native view differ only with the altitude).
    size_view: bool = False
    size_view_px: float = 42.0  # 1.5 grid cells
    # The size view's CNN and FiLM came from `flightapp pretrain-size-view` and stay as they are
    # (stage 1 trains only its projection): the policy's own losses do not teach them the size question.
    size_view_frozen: bool = False
    down_focal_px: float = 112.0  # the down camera's focal length at 224 px (90 deg, sim/camera.py)

    # Qwen2.5-VL backbone
    qwen_path: str | None = None  # local checkpoint directory; None = random weights from qwen_overrides
    qwen_overrides: dict[str, Any] = field(default_factory=dict)  # Qwen2_5_VLConfig kwargs for random init
    lora_r: int = 64
    lora_alpha: int = 128
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")

    # Frequency Token Router
    routed: bool = True  # False = the unrouted ablation: all 128 visual tokens go to the backbone
    n_visual_tokens: int = 50
    n_bank_tokens: int = 10
    gumbel_tau: float = 1.0

    # Phase-dependent Grounding
    n_queries: int = 128
    query_rows: int = 16  # 8 rows front on top, 8 rows down below, as in the stacked image
    query_cols: int = 8
    grounding_horizon: int = 3  # h_g: the heatmap target is the expert waypoint this many steps ahead
    heatmap_sigma_px: float = 28.0  # Gaussian target width, one grid cell of a 224 px view
    # "mask": the highest per-cell probability of the target-mask head (needs target_mask_weight > 0)
    grounded_source: Literal["head", "heatmap", "mask"] = "head"
    grounded_threshold: float = 0.5  # on the grounded head's probability, the heatmap peak or the mask peak

    # DiT action head
    dit_hidden: int = 128
    dit_blocks: int = 3
    dit_heads: int = 4
    dit_mlp_ratio: float = 4.0
    chunk: int = 1  # K
    action_dim: int = 3  # <dx, dz, dyaw>
    euler_steps: int = 16
    flow_eps: float = 1e-3  # tau ~ U(eps, 1 - eps)
    state_dim: int = 6  # p_t (Observation.state_vector())
    history_dim: int = 7  # h_t (inputs.history_vector(): prior bearing + previous action)

    # action range (ActionSpec), by which actions are normalised to [-1, 1]
    dx_range: tuple[float, float] = (DEFAULT_ACTION_SPEC.dx_min, DEFAULT_ACTION_SPEC.dx_max)
    dz_range: tuple[float, float] = (DEFAULT_ACTION_SPEC.dz_min, DEFAULT_ACTION_SPEC.dz_max)
    dyaw_range: tuple[float, float] = (-DEFAULT_ACTION_SPEC.dyaw_max, DEFAULT_ACTION_SPEC.dyaw_max)

    # losses
    flow_weight: float = 1.0
    stop_weight: float = 1.0
    stop_pos_weight: float = 1.0  # raise when stop labels are rare (one or a few per episode)
    heatmap_weight: float = 0.5
    grounded_weight: float = 0.5
    target_mask_weight: float = 0.0  # > 0 adds the per-cell target-mask head and loss (grounding.py)
    # > 0 adds a training-only target-mask head straight on the two 8x8 view grids (before the router):
    # the shortest gradient path from "which cell holds the named object" into the (FiLM) vision encoder
    grid_mask_weight: float = 0.0
    # Not in the preprint: each grounding query also gets its cell's grid-mask logit (times a learned,
    # zero-initialised vector), so "the named object is in this cell" reaches the query states, the
    # stop head and the DiT directly instead of through the low-passed routed tokens (an open-loop probe
    # told to find another object in view: the grid head's peak was on it 4x as often, 26 against 6 %)
    grid_mask_to_queries: bool = False
    # Not in the preprint: > 0 adds this weight times router.routing_information_loss to the
    # perception losses (stage 1), so the bank choice depends on the target text (see there)
    route_info_weight: float = 0.0
    # Not in the preprint: > 0 adds a training-only head on the two 8x8 view grids (before the router)
    # that names, per cell, which of the seen categories it shows, whatever the instruction: a dense
    # "this blob is a bus" signal into the vision encoder, which the text-conditioned losses give only
    # for the one named object (the tiny backbone's failures are same-colour objects of another size)
    category_weight: float = 0.0
    # The category head's classes: the training data's seen categories (held-out ones get no class, so
    # their cells teach only "none of these", never their own word)
    category_classes: tuple[str, ...] = ("truck", "car", "van", "bus", "tent", "container")
    dropout: float = 0.0

    def __post_init__(self) -> None:
        self.vision_channels = tuple(self.vision_channels)
        self.lora_targets = tuple(self.lora_targets)
        self.category_classes = tuple(self.category_classes)
        self.dx_range, self.dz_range, self.dyaw_range = (tuple(map(float, r)) for r in
                                                         (self.dx_range, self.dz_range, self.dyaw_range))
        if self.backbone not in ("tiny", "qwen2.5-vl"):
            raise ValueError(f"unknown backbone {self.backbone!r} (tiny | qwen2.5-vl)")
        if self.query_rows * self.query_cols != self.n_queries:
            raise ValueError(f"n_queries {self.n_queries} != {self.query_rows} x {self.query_cols}")
        if self.routed:
            core = self.n_visual_tokens - self.n_bank_tokens
            if core <= 0 or core % 2:
                raise ValueError(f"n_visual_tokens - n_bank_tokens = {core} must be positive and even (two views)")
            _core_crop(core // 2)
            if not 0 < self.n_bank_tokens <= GRID * GRID:
                raise ValueError(f"n_bank_tokens {self.n_bank_tokens} must be in 1..64")
        if self.grid_mask_to_queries and self.grid_mask_weight <= 0:
            raise ValueError("grid_mask_to_queries needs grid_mask_weight > 0 (the grid mask head)")
        if self.grounded_source == "mask" and self.target_mask_weight <= 0:
            raise ValueError("grounded_source 'mask' needs target_mask_weight > 0 (the mask head)")
        if self.colour_lexicon and self.backbone != "tiny":
            raise ValueError("colour_lexicon is for the tiny backbone (a pretrained VLM knows its colours)")
        if self.grid_attention and self.backbone != "tiny":
            raise ValueError("grid_attention is for the tiny backbone (Qwen's vision tower attends globally)")
        if self.size_lexicon and self.backbone != "tiny":
            raise ValueError("size_lexicon is for the tiny backbone (a pretrained VLM knows sizes)")
        if self.size_altitude and not self.size_lexicon:
            raise ValueError("size_altitude scales the size lexicon: it needs size_lexicon")
        if self.size_view and self.backbone != "tiny":
            raise ValueError("size_view is for the tiny backbone (a pretrained VLM knows sizes)")
        if self.size_view_frozen and not self.size_view:
            raise ValueError("size_view_frozen needs size_view")
        if not self.size_view_px > 0 or not self.down_focal_px > 0:
            raise ValueError("size_view_px and down_focal_px must be positive")

    # derived shapes -------------------------------------------------------------------------
    @property
    def n_core_per_view(self) -> int:
        return (self.n_visual_tokens - self.n_bank_tokens) // 2

    @property
    def core_crop(self) -> tuple[int, int]:
        """Low-pass crop (rows, cols) of the DCT coefficients; 20 tokens per view -> (4, 5)."""
        return _core_crop(self.n_core_per_view)

    @property
    def n_vision_tokens(self) -> int:
        """Visual tokens the backbone sequence actually sees (50 routed, 128 unrouted)."""
        return self.n_visual_tokens if self.routed else 2 * GRID * GRID

    # serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FreqNavConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown FreqNavConfig keys: {sorted(unknown)}")
        return cls(**d)

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> FreqNavConfig:
        p = Path(text_or_path) if not str(text_or_path).lstrip().startswith("{") else None
        return cls.from_dict(json.loads(p.read_text() if p is not None else str(text_or_path)))

    def replace(self, **changes: Any) -> FreqNavConfig:
        return FreqNavConfig.from_dict({**self.to_dict(), **changes})


def tiny(**changes: Any) -> FreqNavConfig:
    """CPU preset: trains on ~50k samples on 2 cores in well under an hour (see bench for step cost)."""
    return FreqNavConfig(**changes)


# A Qwen2.5-VL-3B-Instruct-shaped config for random init (only used when qwen_path is None).
QWEN25_VL_3B = dict(
    text_config=dict(hidden_size=2048, intermediate_size=11008, num_hidden_layers=36, num_attention_heads=16,
                     num_key_value_heads=2, vocab_size=151936, max_position_embeddings=128000,
                     rope_parameters={"rope_type": "default", "rope_theta": 1000000.0,
                                      "mrope_section": [16, 24, 24]}),
    vision_config=dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, out_hidden_size=2048,
                       patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                       fullatt_block_indexes=[7, 15, 23, 31]),
)


def paper(qwen_path: str | None = None, **changes: Any) -> FreqNavConfig:
    """The preprint's sizes: Qwen2.5-VL-3B + LoRA(64, 128, 0.05), 50/10 router, DiT 512 x 8 blocks x 8 heads."""
    base = dict(backbone="qwen2.5-vl", hidden=2048, qwen_path=qwen_path,
                qwen_overrides={} if qwen_path else QWEN25_VL_3B,
                dit_hidden=512, dit_blocks=8, dit_heads=8, heatmap_weight=1.0, grounded_weight=0.5)
    return FreqNavConfig(**{**base, **changes})


PRESETS = {"tiny": tiny, "paper": paper}
