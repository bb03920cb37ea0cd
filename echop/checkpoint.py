"""Checkpoints: the one place that writes, reads and builds models from them.

Two formats:

* a **training checkpoint** (``checkpoints/step_NNNNNNN.pt``, ``best.pt``), written by ``echop train``: model,
  EMA, optimizer, scaler and RNG states, the position in the epoch, the config and the code version, all as
  tensors and plain Python data, so that it loads with ``torch.load(weights_only=True)``;
* **released weights** (``.safetensors``), written by ``echop export-weights``: one set of weights (EMA or raw)
  with the config and code version in the file's metadata. No pickle at all.

Both are untrusted input when they come from elsewhere: neither loader can run code from the file.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import TrainConfig, from_dict
from .errors import EchopError, InputError
from .model.echop import EchoP
from .model.ego_mlp import EgoStatusMLP

WEIGHTS_SUFFIX = ".safetensors"


class CheckpointError(EchopError, RuntimeError):
    """A truncated, corrupt, unsafe or mismatched checkpoint; the message names the file."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic: write a temp file in the same folder, then rename over the target."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


# Plain numeric numpy arrays (an earlier echop stored numpy's RNG state as numpy's own tuple); an object
# array's elements would still go through the restricted unpickler.
NUMPY_DATA = [np.core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def load_checkpoint(path: str | Path) -> dict:
    """A training checkpoint's state, read with ``weights_only=True`` (tensors, plain data and numeric numpy
    arrays only); a checkpoint of an earlier echop is brought to today's layout as it loads."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with torch.serialization.safe_globals(NUMPY_DATA):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "weights_only" in str(e) or "Unsupported global" in str(e):
            raise CheckpointError(
                f"checkpoint {path} holds Python objects besides tensors and plain data, so it was not loaded (a "
                f"pickled object can run code); use a checkpoint written by `echop train` or weights written by "
                f"`echop export-weights`") from None
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({type(e).__name__}: {e}); "
                              f"resume from an earlier one in the same folder") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise CheckpointError(f"{path} is not an echop checkpoint (no 'model'/'config' entries)")
    rng = state.get("rng")
    if isinstance(rng, dict) and isinstance(rng.get("numpy"), tuple):  # an earlier echop's layout
        rng["numpy"] = _numpy_state(rng["numpy"])
    return state


def _numpy_state(state: tuple) -> dict:
    """numpy's legacy RNG state tuple (MT19937, key, pos, has_gauss, gauss) as tensors and plain data."""
    _, key, pos, has_gauss, gauss = state
    return {"key": torch.from_numpy(np.asarray(key, np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
            "gauss": float(gauss)}


def rng_state() -> dict:
    """Python, numpy, torch (and CUDA) RNG states as tensors and plain data."""
    return {"python": random.getstate(), "torch": torch.get_rng_state(), "numpy": _numpy_state(np.random.get_state()),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(s: dict) -> None:
    n = s["numpy"]
    random.setstate(s["python"]), torch.set_rng_state(s["torch"])
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    if s["cuda"]:
        torch.cuda.set_rng_state_all(s["cuda"])


def build_model(cfg: TrainConfig) -> nn.Module:
    if cfg.planner == "echop":
        return EchoP(cfg.model)
    if cfg.planner == "ego_mlp":
        return EgoStatusMLP()
    raise InputError(f"planner must be 'echop' or 'ego_mlp', got {cfg.planner!r}")


def export_weights(checkpoint: str | Path, out: str | Path, weights: str = "ema") -> Path:
    """A training checkpoint's EMA (or raw) weights as ``.safetensors``, the config in its metadata."""
    from safetensors.torch import save_file

    out = Path(out)
    if out.suffix != WEIGHTS_SUFFIX:
        raise InputError(f"--out {out}: released weights end in {WEIGHTS_SUFFIX}")
    state = load_checkpoint(checkpoint)
    tensors = {k: v.contiguous() for k, v in state["ema" if weights == "ema" else "model"].items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    save_file(tensors, str(tmp), metadata={"format": "echop-weights", "config": json.dumps(state["config"]),
                                          "code_version": state.get("code_version", "?"), "weights": weights,
                                          "step": str(state.get("step", 0))})
    os.replace(tmp, out)
    return out


def _load_weights_file(path: Path) -> tuple[dict, dict]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:
        raise CheckpointError(f"weights file {path} is truncated or corrupt ({type(e).__name__}: {e}); "
                              f"export it again with `echop export-weights`") from None
    if meta.get("format") != "echop-weights" or "config" not in meta:
        raise CheckpointError(f"{path} is not an echop weights file (no echop metadata); write one with "
                              f"`echop export-weights`")
    return tensors, json.loads(meta["config"])


def load_model(checkpoint: str | Path, weights: str = "ema", inference: bool = True,
               compile: bool = False, device: str | torch.device = "cpu") -> tuple[nn.Module, TrainConfig]:
    """A model in eval mode on ``device`` and its config, from a training checkpoint (its EMA ``"ema"`` or raw
    ``"raw"`` weights) or from a ``.safetensors`` weights file (the weights it holds; ``weights`` is ignored).
    ``inference``: prepared for inference only on that device (a camera model's BatchNorm folded,
    channels-last backbone, Winograd convolutions on the CPU; ``EchoP.prepare_for_inference``, which also
    compiles it with ``compile``); False keeps it as trained."""
    path = Path(checkpoint)
    if path.suffix == WEIGHTS_SUFFIX:
        if not path.is_file():
            raise CheckpointError(f"weights file {path} does not exist")
        tensors, config = _load_weights_file(path)
    else:
        state = load_checkpoint(path)
        tensors, config = state["ema" if weights == "ema" else "model"], state["config"]
    cfg = from_dict(config)
    model = build_model(cfg)
    try:
        model.load_state_dict(tensors)
    except RuntimeError as e:
        raise CheckpointError(f"{path} does not match the model its config describes ({str(e).splitlines()[0]})") from None
    model.eval().to(device)
    if inference and hasattr(model, "prepare_for_inference"):
        model.prepare_for_inference(compile=compile)
    return model, cfg
