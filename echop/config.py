"""Typed training configuration: nested dataclasses, presets, ``key=value`` / YAML overrides.

Overrides address fields by dotted path (``model.cfc=false``, ``optim.lr=1e-4``); values are parsed as
YAML scalars. An unknown key is an error that names it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .data.dataset import DataConfig
from .errors import ConfigError
from .model.backbone import BackboneConfig
from .model.echop import LossWeights, ModelConfig, paper, tiny


@dataclass(frozen=True)
class OptimConfig:
    """SSR's optimisation (spec architecture.md section 7)."""

    lr: float = 5e-5
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    warmup_iters: int = 500
    warmup_ratio: float = 1.0 / 3
    min_lr_ratio: float = 1e-3  # cosine decay per epoch down to lr * min_lr_ratio
    grad_clip: float = 35.0
    ema_decay: float = 0.999
    epochs: int = 12


@dataclass(frozen=True)
class TrainConfig:
    planner: str = "echop"  # "echop" (EchoP / SSR with model.cfc=false) or "ego_mlp" (the AD-MLP-style baseline)
    model: ModelConfig = field(default_factory=paper)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train_infos: str = ""
    val_infos: str = ""
    run_dir: str = "runs/echop"
    batch_size: int = 1  # per process
    workers: int = 2
    seed: int = 0
    amp: str = "bf16"  # "bf16", "fp16" or "none"; autocast is used on GPU only
    max_steps: int = 0  # stop after this many optimizer steps (0: train all epochs)
    subset: int = 0  # train on this many scored samples spread evenly over train_infos (0: all); overfitting checks
    save_every: int = 0  # also checkpoint every N steps (0: at epoch ends only)
    keep_last: int = 3
    max_nonfinite: int = 5  # consecutive non-finite losses before training stops
    log_every: int = 10


def preset(name: str) -> TrainConfig:
    if name == "paper":
        return TrainConfig()
    if name == "tiny":
        model = tiny()
        return TrainConfig(model=model, data=DataConfig(image_size=model.image_size, wrap_yaw_delta=True), workers=0,
                           amp="none", optim=OptimConfig(lr=1e-4, warmup_iters=10, epochs=3, ema_decay=0.99))  # short CPU runs
    raise ConfigError(f"unknown preset {name!r}; choose from paper, tiny")


# Settings in which the ``tiny`` preset departs from SSR and the paper (whose values the ``paper`` preset keeps),
# and why: docs/why_the_planner_did_not_learn.md measures each one.
SHORT_BUDGET = {
    "model.traj_norm": "the waypoint head regresses offsets standardised per command and step (training-set "
                       "statistics), so each mode starts at its command's mean; in metres it starts near 0 and Adam "
                       "needs thousands of steps before the modes turn apart",
    "model.can_bus_norm": "can_bus is standardised before can_bus_mlp, whose closing LayerNorm otherwise divides out "
                          "the ego's speed (doubling the motion moved the initial plan by 0.03 m)",
    "model.world_model_grad": "the BEV losses train the world model and the echo pass but send no gradient into the "
                              "encoder and the planned trajectory through the world model's inputs; at full strength "
                              "they are ~350x L_traj's gradient and collapse the BEV in ~200 steps",
    "data.wrap_yaw_delta": "the can_bus yaw delta is wrapped into [-180, 180) deg; as released it jumps by 360 deg "
                           "when the heading crosses 0, which would swamp can_bus_norm's statistics",
}


def get(cfg, path: str):
    """``cfg.a.b`` for ``path`` = ``"a.b"``."""
    for key in path.split("."):
        cfg = getattr(cfg, key)
    return cfg


def departures(cfg: TrainConfig) -> list[dict]:
    """The ``SHORT_BUDGET`` settings of ``cfg`` that differ from the paper's: key, value, faithful value, why.
    The ego-status MLP uses none of them."""
    if cfg.planner != "echop":
        return []
    faithful = TrainConfig()
    return [{"key": k, "value": get(cfg, k), "faithful": get(faithful, k), "why": why}
            for k, why in SHORT_BUDGET.items() if get(cfg, k) != get(faithful, k)]


NESTED = {"model": ModelConfig, "data": DataConfig, "optim": OptimConfig, "backbone": BackboneConfig, "loss": LossWeights}


def apply(cfg, updates: dict, prefix: str = ""):
    """Return ``cfg`` with nested ``updates`` applied; unknown keys raise ``KeyError`` with their path."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    changes = {}
    for key, value in updates.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"unknown config key {path!r}; valid keys here: {', '.join(sorted(fields))}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {path!r} is a section; set its fields, e.g. {path}.<field>=...")
            changes[key] = apply(current, value, f"{path}.")
        else:
            changes[key] = _coerce(path, current, value)
    return dataclasses.replace(cfg, **changes)


def _coerce(path: str, current, value):
    """Give ``value`` the type of the field's current value (YAML reads ``1e-3`` as a string)."""
    try:
        if isinstance(current, bool):
            if not isinstance(value, bool):
                raise ValueError
            return value
        if isinstance(current, (int, float)) and isinstance(value, (int, float, str)) and not isinstance(value, bool):
            return type(current)(float(value)) if isinstance(current, float) else int(value)
        if isinstance(current, tuple) and isinstance(value, (list, tuple)):
            return tuple(value)
        if isinstance(current, str) and not isinstance(value, str):
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"config key {path!r} expects a {type(current).__name__}, got {value!r}") from None
    return value


def parse_overrides(items: list[str]) -> dict:
    """``["model.cfc=false", "optim.lr=1e-4"]`` -> nested dict."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def load(preset_name: str, yaml_file: str | None = None, overrides: list[str] | None = None) -> TrainConfig:
    cfg = preset(preset_name)
    if yaml_file:
        data = yaml.safe_load(Path(yaml_file).read_text()) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{yaml_file} must hold a mapping of config keys")
        cfg = apply(cfg, data)
    return apply(cfg, parse_overrides(overrides or []))


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(data: dict) -> TrainConfig:
    """Rebuild a config saved in a checkpoint (missing fields take today's defaults)."""
    return apply(TrainConfig(), data)
