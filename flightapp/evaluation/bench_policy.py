"""Policy latency benchmark: routed (50 visual tokens) vs unrouted (128), per stage of one step.

One step = one observation (batch 1) through the vision encoder, the backbone (text + router +
sequence model + grounding heads) and the action head (16 Euler steps of the DiT + stop head),
timed separately with random weights. The router acts after the vision encoder, so only the
backbone's sequence shrinks; the ratio the sequence lengths predict for it (linear cost in the
number of tokens) is reported beside the measured one.

``paper`` uses the preprint's DiT (512 x 8 blocks x 8 heads) and a real Qwen2.5-VL architecture with
random weights: at its 3B size on CUDA, and on a CPU reduced to a small LM (``PAPER_CPU_QWEN``:
hidden 512, 4 layers, vision depth 4), since a random 3B model is neither quick to build nor to
run there. ``tiny`` is the CPU preset as trained.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch

from flightapp.freqnav.backbones import tiny_qwen_overrides
from flightapp.freqnav.config import FreqNavConfig, paper, tiny
from flightapp.freqnav.inputs import history_vector, stack_views, to_tensors
from flightapp.freqnav.model import FreqNavModel

PAPER_CPU_QWEN = tiny_qwen_overrides(hidden=512, layers=4, vision_depth=4)
INSTRUCTION = "land on the red pickup truck next to the white shed"


def _config(name: str, routed: bool, device: torch.device) -> FreqNavConfig:
    if name == "tiny":
        return tiny(routed=routed)
    if name == "paper":
        if device.type == "cuda":
            return paper(routed=routed)
        return paper(routed=routed, hidden=512, qwen_overrides=PAPER_CPU_QWEN)
    raise ValueError(f"unknown bench config {name!r} (tiny | paper)")


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1000.0
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "mean_ms": float(a.mean())}


def _timer(model: FreqNavModel) -> Callable[[], tuple[tuple[float, ...], int, int]]:
    """A closure timing one step: ((vision, backbone, action_head, total) seconds, seq_len, visual tokens)."""
    dev = model.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    rng = np.random.default_rng(0)
    obs = {"front": rng.integers(0, 255, (1, 224, 224, 3), dtype=np.uint8),
           "down": rng.integers(0, 255, (1, 224, 224, 3), dtype=np.uint8),
           "instruction": [INSTRUCTION], "state": rng.standard_normal((1, 6)).astype(np.float32),
           "history": history_vector(None)[None]}
    b = to_tensors(obs, dev)
    extra = 1 if model.config.backbone == "qwen2.5-vl" else 0  # Qwen's <|vision_end|>

    @torch.inference_mode()
    def step() -> tuple[tuple[float, ...], int, int]:
        sync()
        t0 = time.perf_counter()
        text = model.backbone.encode_text(b["instruction"])
        front, down = model.backbone.encode_vision(stack_views(b["front"], b["down"]), text)
        sync()
        t1 = time.perf_counter()
        routed = model.router(front, down, text.pooled, stochastic=False)
        q = model.backbone.forward_sequence(routed.tokens, text, model.grounding.embeddings(1)).float()
        model.grounding.heatmap_logits(q), model.grounding.grounded_logit(q)
        sync()
        t2 = time.perf_counter()
        ctx = model.action_head.context(q, b["state"], b["history"])
        model.action_head.sample(ctx)
        model.action_head.stop_logit(ctx)
        sync()
        t3 = time.perf_counter()
        seq = text.tokens.shape[1] + routed.tokens.shape[1] + extra + q.shape[1]
        return (t1 - t0, t2 - t1, t3 - t2, t3 - t0), seq, int(routed.tokens.shape[1])

    return step


STAGES = ("vision", "backbone", "action_head", "total")


def bench_policy(configs: Iterable[str] = ("tiny", "paper"), steps: int = 20, warmup: int = 3,
                 device: str | None = None, threads: int | None = None,
                 print_fn: Callable[[str], None] | None = print, seed: int = 0) -> dict[str, Any]:
    """Per-step latency p50/p95 of routed vs unrouted models; see the module docstring for what is timed.

    Returns a JSON-able dict: {"device", "threads", "steps", "configs": {name: {"routed": {...},
    "unrouted": {...}, "predicted_backbone_ratio", "measured_backbone_ratio", "measured_total_ratio"}},
    "speedup_routed_vs_unrouted"} where the last is the tiny preset's unrouted / routed p50 of the
    whole step (or the first config's when tiny is not benchmarked).
    """
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if threads:
        torch.set_num_threads(threads)
    out: dict[str, Any] = {"device": str(dev) if dev.type != "cuda" else torch.cuda.get_device_name(dev),
                           "threads": torch.get_num_threads(), "steps": steps, "configs": {}}
    for name in configs:
        res: dict[str, Any] = {}
        models, timers = {}, {}
        for key, routed in (("routed", True), ("unrouted", False)):
            torch.manual_seed(seed)
            models[key] = FreqNavModel(_config(name, routed, dev)).to(dev).eval()
            timers[key] = _timer(models[key])
        samples: dict[str, list[tuple[float, ...]]] = {"routed": [], "unrouted": []}
        meta: dict[str, tuple[int, int]] = {}
        for i in range(warmup + steps):  # interleaved, so load drift on a shared machine hits both alike
            for key in ("routed", "unrouted"):
                t, seq, nvis = timers[key]()
                meta[key] = (seq, nvis)
                if i >= warmup:
                    samples[key].append(t)
        for key in ("routed", "unrouted"):
            cols = list(zip(*samples[key]))
            res[key] = {"seq_len": meta[key][0], "visual_tokens": meta[key][1],
                        "params": models[key].num_parameters(),
                        **{s: _pct(list(c)) for s, c in zip(STAGES, cols)}}
        del models, timers
        r, u = res["routed"], res["unrouted"]
        res["predicted_backbone_ratio"] = u["seq_len"] / r["seq_len"]
        res["measured_backbone_ratio"] = u["backbone"]["p50_ms"] / r["backbone"]["p50_ms"]
        res["measured_total_ratio"] = u["total"]["p50_ms"] / r["total"]["p50_ms"]
        out["configs"][name] = res
        if print_fn:
            for k in ("routed", "unrouted"):
                x = res[k]
                print_fn(f"{name:5s} {k:8s} tokens {x['visual_tokens']:3d} seq {x['seq_len']:3d}  "
                         + "  ".join(f"{s} {x[s]['p50_ms']:7.1f}/{x[s]['p95_ms']:7.1f} ms"
                                     for s in ("vision", "backbone", "action_head", "total")) + "  (p50/p95)")
            print_fn(f"{name:5s} backbone unrouted/routed: predicted {res['predicted_backbone_ratio']:.2f}x "
                     f"(sequence {u['seq_len']}/{r['seq_len']}), measured {res['measured_backbone_ratio']:.2f}x; "
                     f"whole step measured {res['measured_total_ratio']:.2f}x")
    first = "tiny" if "tiny" in out["configs"] else next(iter(out["configs"]), None)
    out["speedup_routed_vs_unrouted"] = out["configs"][first]["measured_total_ratio"] if first else None
    return out


if __name__ == "__main__":  # python -m flightapp.evaluation.bench_policy [steps]
    import sys

    print(json.dumps(bench_policy(steps=int(sys.argv[1]) if len(sys.argv) > 1 else 20), indent=2))
