"""Checkpoint files of the perception nets: one torch file holding the format version,
the architecture and its settings, the weights, the training config and the metrics.

Loading checks all of it (every weight finite, too) and fails with one message naming the
file, what is wrong and how to make a new one, instead of a torch traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from russ_sim.atomic import atomic_path

FORMAT = "russ_sim.perception.checkpoint/1"
# Shipped inside the package (package-data), unlike assets/ which paths.py resolves.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
ARCHITECTURES = ("unet_vgg16", "bmode_unet")
_REMEDY = {
    "unet_vgg16": "train one with `russ-sim train-seg --variant VARIANT --out FILE`",
    "bmode_unet": "train one with `russ-sim train-bmode --out FILE`",
}


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupt, or not the network asked for."""


def save_checkpoint(path: Path, *, arch: str, arch_config: dict, state_dict: dict, train_config: dict,
                    metrics: dict) -> None:
    """Write atomically (temporary file in the same folder, then rename)."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"arch must be one of {ARCHITECTURES}, got {arch!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "arch": arch, "arch_config": dict(arch_config),
            "state_dict": {k: v.detach().cpu().contiguous() for k, v in state_dict.items()},
            "train_config": dict(train_config), "metrics": dict(metrics)}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def read_checkpoint(path: Path, arch: str) -> dict[str, Any]:
    """The checked content of a checkpoint of architecture `arch`."""
    path = Path(path)
    remedy = _REMEDY.get(arch, "")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is missing; {remedy} (shipped ones live in {WEIGHTS_DIR})")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, wrong file type, bad pickle: all mean "corrupt"
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file ({type(exc).__name__}: {exc}); "
                              f"{remedy}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"checkpoint {path} has format {found!r}, expected {FORMAT!r}; {remedy}")
    if blob.get("arch") != arch:
        raise CheckpointError(f"checkpoint {path} holds a {blob.get('arch')!r} network, expected {arch!r}")
    for key in ("arch_config", "state_dict", "train_config", "metrics"):
        if not isinstance(blob.get(key), dict):
            raise CheckpointError(f"checkpoint {path} lacks {key!r}; {remedy}")
    for name, t in blob["state_dict"].items():  # a NaN weight would load and give empty masks
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            # numpy's test: ~1 ms for a net here, torch's per-tensor calls take tens of ms
            finite = np.isfinite((t.float() if t.dtype == torch.bfloat16 else t).numpy())
            if not finite.all():
                raise CheckpointError(f"checkpoint {path}: tensor {name!r} holds {finite.size - int(finite.sum())} "
                                      f"NaN/inf value(s) of {finite.size}; {remedy}")
    return blob


def load_state(model: torch.nn.Module, blob: dict, path: Path) -> None:
    """Copy the weights into `model`; any missing, extra or mis-shaped tensor is an error."""
    own = model.state_dict()
    got = blob["state_dict"]
    missing = sorted(set(own) - set(got))
    extra = sorted(set(got) - set(own))
    shape = [k for k in own if k in got and tuple(own[k].shape) != tuple(got[k].shape)]
    if missing or extra or shape:
        detail = "; ".join(s for s in (
            f"missing {missing[:3]}{'…' if len(missing) > 3 else ''}" if missing else "",
            f"unexpected {extra[:3]}{'…' if len(extra) > 3 else ''}" if extra else "",
            "shape mismatch " + ", ".join(f"{k} {tuple(got[k].shape)} vs {tuple(own[k].shape)}" for k in shape[:3])
            if shape else "") if s)
        raise CheckpointError(f"checkpoint {path} does not fit the network {blob['arch_config']}: {detail}")
    model.load_state_dict(got)
