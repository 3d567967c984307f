"""Checkpoints: ``model.safetensors`` + ``config.json`` + ``meta.json`` in one directory.

The frozen all-MiniLM-L6-v2 is not in the module tree, so it never enters a checkpoint (it comes
from its package); with a pretrained Qwen (``qwen_path``) only the LoRA adapters and FreqNav's own
modules are saved and the base weights reload from ``qwen_path``. ``meta.json`` carries training
info and the SHA-256 of ``model.safetensors``, checked on load to catch truncated or altered files.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import torch

from flightapp.freqnav.config import FreqNavConfig
from flightapp.freqnav.model import FreqNavModel

WEIGHTS, CONFIG, META = "model.safetensors", "config.json", "meta.json"
FORMAT = "freqnav-checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message is one line, fit for the operator."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(model: FreqNavModel, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint directory ``path`` (created if needed); returns it."""
    from safetensors.torch import save_file  # deferred: [policy] extra, needed only to write or read

    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    skip = model.extra_weight_exclusions()
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items() if k not in skip}
    save_file(state, str(out / WEIGHTS), metadata={"format": FORMAT})
    model.config.to_json(out / CONFIG)
    info = {"format": FORMAT, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "sha256": _sha256(out / WEIGHTS),
            "num_parameters": model.num_parameters(), "num_saved_tensors": len(state),
            "torch": torch.__version__, **(meta or {})}
    (out / META).write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return out


def read_meta(path: str | Path) -> dict[str, Any]:
    p = Path(path) / META
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path}: missing {META}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {path}: {META} is not valid JSON ({e})") from None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu", verify_hash: bool = True,
                    config_changes: dict[str, Any] | None = None) -> FreqNavModel:
    """Rebuild the model from ``path``; raises CheckpointError (one line) on any problem. Returns eval mode.

    ``config_changes`` (for fine-tuning) rebuilds with an amended config; weights of modules that
    the change adds (e.g. ``film``) may be missing and keep their fresh initialisation.
    """
    from safetensors import SafetensorError  # deferred: [policy] extra, needed only to write or read
    from safetensors.torch import load_file

    root = Path(path)
    if not root.is_dir():
        raise CheckpointError(f"checkpoint {root}: no such directory")
    for name in (WEIGHTS, CONFIG, META):
        if not (root / name).is_file():
            raise CheckpointError(f"checkpoint {root}: missing {name}")
    try:
        config = FreqNavConfig.from_json(root / CONFIG)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint {root}: bad {CONFIG}: {str(e).splitlines()[0]}") from None
    meta = read_meta(root)
    if verify_hash and meta.get("sha256") and meta["sha256"] != _sha256(root / WEIGHTS):
        raise CheckpointError(f"checkpoint {root}: {WEIGHTS} does not match the sha256 in {META} (corrupt or replaced)")
    try:
        state = load_file(str(root / WEIGHTS))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {root}: corrupt {WEIGHTS} ({str(e).splitlines()[0]})") from None
    try:
        added: set[str] = set()
        if config_changes:
            changed = config.replace(**config_changes)
            with torch.device("meta"):  # only the key names are needed
                added = set(FreqNavModel(changed).state_dict()) - set(FreqNavModel(config).state_dict())
            config = changed
        model = FreqNavModel(config)
    except Exception as e:  # e.g. qwen_path missing on this machine
        raise CheckpointError(f"checkpoint {root}: cannot build the model: {str(e).splitlines()[0]}") from None
    expected = set(model.state_dict()) - model.extra_weight_exclusions()
    missing, unexpected = sorted(expected - set(state) - added), sorted(set(state) - expected)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {root}: weights do not match {CONFIG} "
                              f"({len(missing)} missing e.g. {missing[:2]}, {len(unexpected)} unexpected e.g. {unexpected[:2]})")
    own = model.state_dict()
    bad = [k for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise CheckpointError(f"checkpoint {root}: weights do not match {CONFIG}: {bad[0]} is "
                              f"{tuple(state[bad[0]].shape)}, config expects {tuple(own[bad[0]].shape)}")
    model.load_state_dict(state, strict=False)
    return model.to(device).eval()
