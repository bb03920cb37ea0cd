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
    train_infos: str = ""  # an info file, or several as a.pkl,b.pkl (a dataset and its DAgger data)
    val_infos: str = ""
    run_dir: str = "runs/echop"
    batch_size: int = 1  # per process
    workers: int = 2
    seed: int = 0
    amp: str = "bf16"  # "bf16", "fp16" or "none"; autocast is used on GPU only
    max_steps: int = 0  # stop after this many optimizer steps (0: train all epochs)
    subset: int = 0  # train on this many scored samples spread evenly over train_infos (0: all); overfitting checks
    command_repeat: bool = False  # repeat the turning samples in each epoch (dataset.repeat_by_command); False = SSR
    save_every: int = 0  # also checkpoint every N steps (0: at epoch ends only)
    keep_last: int = 3
    max_nonfinite: int = 5  # consecutive non-finite losses before training stops
    log_every: int = 10
    trunk_cache: int = 0  # frames whose frozen-trunk features are kept (Backbone.cache_trunk: those that run in
    # evaluation mode, the history and future frames; the current frame is looked up, never stored); 0: off. Needs
    # frozen_stages=4.


def preset(name: str) -> TrainConfig:
    if name == "paper":
        return TrainConfig()
    if name == "tiny":
        model = tiny()
        # short CPU runs: no image augmentation, so that every frame's frozen-trunk features and decoded images are
        # computed once and each step costs about a third (docs/cameras.md)
        data = DataConfig(image_size=model.image_size, wrap_yaw_delta=True, photometric=False, grid_mask=False, image_cache=2048)
        return TrainConfig(model=model, data=data, workers=0, amp="none", trunk_cache=2048,
                           optim=OptimConfig(lr=1e-4, warmup_iters=10, epochs=3, ema_decay=0.99))
    raise ConfigError(f"unknown preset {name!r}; choose from paper, tiny")


# Settings in which the ``tiny`` preset departs from SSR and the paper (whose values the ``paper`` preset keeps),
# and why: docs/why_the_planner_did_not_learn.md measures each one.
SHORT_BUDGET = {
    "model.traj_norm": "the waypoint head regresses offsets standardised per command and step (training-set "
                       "statistics), so each mode starts at its command's mean; without it the demo's right-turn "
                       "plans end at +1.6 m instead of +4.7 m (GT +6.0 m)",
    "model.can_bus_norm": "can_bus is standardised before can_bus_mlp; it helped at 32 channels, but at 128 the demo "
                          "scored 1.16 m without it against 1.29 m with it (one seed, before the prev_exists and future "
                          "can_bus fixes): on only because the demo and the study were run with it",
    "model.world_model_grad": "the BEV losses train the world model and, through the echo pass, the scene modules, but "
                              "send no gradient into the encoder and the plan; at full strength they give the trunk "
                              "~130x L_traj's gradient at initialisation and collapsed the BEV at 32 channels",
    "data.wrap_yaw_delta": "the can_bus yaw delta is wrapped into [-180, 180) deg; as released it jumps by 360 deg "
                           "when the heading crosses 0 (on the demo, before the history fixes: 1.29 m wrapped, 1.32 m not)",
    "model.backbone.out_stage": "the FPN reads C3 (stride 8: 16 x 8 cells per 128 x 64 image) instead of C5 (4 x 2, where a "
                                "whole camera's ground falls in one row of cells); with it the trunk costs about half",
    "data.photometric": "no photometric distortion, so that the current frame's frozen-trunk features and decoded images "
                        "are reused too (trunk_cache, image_cache), which makes 3x the steps affordable; on the demo with "
                        "it back at 2880 steps EchoP scored 1.16 m against 1.11 m (one seed, docs/cameras.md)",
    "data.grid_mask": "no GridMask, for the same reason as data.photometric (measured with it)",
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


def _rules(c: TrainConfig):
    """(key, ok, what is allowed) for every field with a range or a relation to another field."""
    m, d, o, b = c.model, c.data, c.optim, c.model.backbone
    two_positive = lambda v: len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v)  # noqa: E731
    pc = m.pc_range
    return [
        ("planner", c.planner in ("echop", "ego_mlp"), "'echop' or 'ego_mlp'"),
        ("batch_size", c.batch_size >= 1, "an integer >= 1"),
        ("workers", c.workers >= 0, "an integer >= 0"),
        ("seed", c.seed >= 0, "an integer >= 0"),
        ("amp", c.amp in ("bf16", "fp16", "none"), "'bf16', 'fp16' or 'none'"),
        ("max_steps", c.max_steps >= 0, "an integer >= 0 (0: all epochs)"),
        ("subset", c.subset >= 0, "an integer >= 0 (0: all samples)"),
        ("save_every", c.save_every >= 0, "an integer >= 0 (0: at epoch ends only)"),
        ("keep_last", c.keep_last >= 1, "an integer >= 1"),
        ("max_nonfinite", c.max_nonfinite >= 1, "an integer >= 1"),
        ("log_every", c.log_every >= 1, "an integer >= 1"),
        ("trunk_cache", c.trunk_cache >= 0 and (c.trunk_cache == 0 or b.frozen_stages == 4 or c.planner != "echop"),
         f"an integer >= 0, and 0 unless the whole trunk is frozen (model.backbone.frozen_stages=4, not {b.frozen_stages})"),
        ("optim.lr", o.lr > 0, "a number > 0"),
        ("optim.weight_decay", o.weight_decay >= 0, "a number >= 0"),
        ("optim.backbone_lr_mult", o.backbone_lr_mult >= 0, "a number >= 0"),
        ("optim.warmup_iters", o.warmup_iters >= 0, "an integer >= 0"),
        ("optim.warmup_ratio", 0 < o.warmup_ratio <= 1, "a number in (0, 1]"),
        ("optim.min_lr_ratio", 0 <= o.min_lr_ratio <= 1, "a number in [0, 1]"),
        ("optim.grad_clip", o.grad_clip > 0, "a number > 0"),
        ("optim.ema_decay", 0 <= o.ema_decay < 1, "a number in [0, 1)"),
        ("optim.epochs", o.epochs >= 1, "an integer >= 1"),
        ("data.image_size", two_positive(d.image_size), "two integers > 0, [width, height]"),
        ("data.pad_divisor", d.pad_divisor >= 1, "an integer >= 1"),
        ("data.history", d.history >= 0, "an integer >= 0"),
        ("data.history_candidates", d.history_candidates >= d.history, f"an integer >= data.history ({d.history})"),
        ("data.future_offset", d.future_offset >= 1, "an integer >= 1"),
        ("data.grid_mask_prob", 0 <= d.grid_mask_prob <= 1, "a number in [0, 1]"),
        ("data.mirror", 0 <= d.mirror <= 1, "a number in [0, 1] (0: no mirrored samples)"),
        ("data.on_corrupt", d.on_corrupt in ("fail", "skip"), "'fail' or 'skip'"),
        ("model.image_size", two_positive(m.image_size) and tuple(m.image_size) == tuple(d.image_size),
         f"two integers > 0 equal to data.image_size ({list(d.image_size)})"),
        ("model.heads", m.heads >= 1, "an integer >= 1"),
        ("model.dim", m.dim >= 2 and m.dim % m.heads == 0 and m.dim % 2 == 0,
         f"an even multiple of model.heads ({m.heads}): the heads split it, the BEV's row and column positions halve it"),
        ("model.ffn", m.ffn >= 1, "an integer >= 1"),
        ("model.bev_h", m.bev_h >= 1, "an integer >= 1"),
        ("model.bev_w", m.bev_w >= 1, "an integer >= 1"),
        ("model.pc_range", len(pc) == 6 and pc[0] < pc[3] and pc[1] < pc[4] and pc[2] < pc[5],
         "six numbers [x0, y0, z0, x1, y1, z1] with x0 < x1, y0 < y1, z0 < z1"),
        ("model.encoder_layers", m.encoder_layers >= 1, "an integer >= 1"),
        ("model.tsa_points", m.tsa_points >= 1, "an integer >= 1"),
        ("model.pillar_heights", m.pillar_heights >= 1, "an integer >= 1"),
        ("model.sca_points", m.sca_points >= 1 and m.sca_points % m.pillar_heights == 0,
         f"a multiple of model.pillar_heights ({m.pillar_heights})"),
        ("model.num_tokens", m.num_tokens >= 1, "an integer >= 1"),
        ("model.latent_layers", m.latent_layers >= 0, "an integer >= 0"),
        ("model.world_model_layers", m.world_model_layers >= 1, "an integer >= 1"),
        ("model.steps", m.steps == 6, "6 (the labels and metrics use 6 steps at 2 Hz)"),
        ("model.num_commands", m.num_commands == 3, "3 (right, left, straight)"),
        ("model.num_cams", m.num_cams == 6, "6 (the nuScenes rig)"),
        ("model.dropout", 0 <= m.dropout < 1, "a number in [0, 1)"),
        ("model.world_model_grad", 0 <= m.world_model_grad <= 1, "a number in [0, 1]"),
        ("model.ego_dropout", 0 <= m.ego_dropout <= 1, "a number in [0, 1]"),
        ("model.loss.traj", m.loss.traj >= 0, "a number >= 0"),
        ("model.loss.futbev", m.loss.futbev >= 0, "a number >= 0"),
        ("model.loss.curbev", m.loss.curbev >= 0, "a number >= 0"),
        ("model.loss.appearance", m.loss.appearance >= 0, "a number >= 0"),
        ("model.loss.drivable", m.loss.drivable >= 0, "a number >= 0"),
        ("model.backbone.depth", b.depth in (18, 34, 50, 101), "18, 34, 50 or 101"),
        ("model.backbone.out_channels", b.out_channels == m.dim, f"equal to model.dim ({m.dim})"),
        ("model.backbone.frozen_stages", 0 <= b.frozen_stages <= 4, "an integer in 0..4"),
        ("model.backbone.out_stage", 1 <= b.out_stage <= 4, "an integer in 1..4 (4: C5, as SSR)"),
    ]


def validate(cfg: TrainConfig) -> TrainConfig:
    """Every range and relation between fields, checked before any work starts: a ``ConfigError`` that names
    each bad key, its value and what is allowed."""
    bad = [f"{key}={get(cfg, key)!r} (allowed: {allowed})" for key, ok, allowed in _rules(cfg) if not ok]
    if bad:
        raise ConfigError("bad config value(s): " + "; ".join(bad))
    return cfg


def load(preset_name: str, yaml_file: str | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """A preset, then the YAML file's values, then the ``key=value`` overrides; validated."""
    cfg = preset(preset_name)
    if yaml_file:
        if not Path(yaml_file).is_file():
            raise ConfigError(f"config file {yaml_file} does not exist")
        try:
            data = yaml.safe_load(Path(yaml_file).read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {yaml_file} is not valid YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{yaml_file} must hold a mapping of config keys")
        cfg = apply(cfg, data)
    return validate(apply(cfg, parse_overrides(overrides or [])))


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(data: dict) -> TrainConfig:
    """Rebuild a config saved in a checkpoint (missing fields take today's defaults); validated."""
    if not isinstance(data, dict):
        raise ConfigError(f"a saved config must be a mapping of config keys, got {type(data).__name__}")
    return validate(apply(TrainConfig(), data))
