"""EchoP: SSR's planner plus the Current -> Future -> Current cycle (paper Fig. 2).

Shapes: B batch, N = 6 cameras, HW = bev_h * bev_w BEV cells, C channels, N_s scene tokens,
N_c = 3 commands (0 right, 1 left, 2 straight), N_t = 6 steps. Trajectories are per-step offsets in the
current LiDAR frame (x right, y forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import nn
from torch.nn import functional as F

from ..data.infos import PC_RANGE
from .backbone import Backbone, BackboneConfig
from .bev_encoder import BEVEncoder
from .drivable_head import DrivableHead
from .ground_appearance import GroundAppearance
from .planner import WaypointDecoder, WaypointQueries, select_command, trajectory_loss
from .scene_tokens import SceneEncoder
from .world_model import WorldModel

REVERSED_COMMAND = (1, 0, 2)  # right <-> left, straight kept (the echo pass)
EGO_STATUS_DIM = 9 + 4 + 9  # can_bus[7:16], ego_his_trajs [2, 2], ego_lcf_feat [9] (ModelConfig.ego_in_head)


@dataclass(frozen=True)
class LossWeights:
    traj: float = 1.0
    futbev: float = 0.5
    curbev: float = 0.1
    appearance: float = 0.0  # the BEV reconstructs the cameras' ground colour (ground_appearance.py); 0 = as released
    drivable: float = 0.0  # the BEV segments the map's drivable area (drivable_head.py); 0 = as released


@dataclass(frozen=True)
class ModelConfig:
    """Model hyper-parameters; ``paper()`` and ``tiny()`` are the presets."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    image_size: tuple[int, int] = (640, 360)  # (W, H) before padding to a multiple of 32
    dim: int = 256
    heads: int = 8
    ffn: int = 512
    bev_h: int = 100
    bev_w: int = 100
    pc_range: tuple[float, ...] = PC_RANGE
    encoder_layers: int = 3
    tsa_points: int = 4
    sca_points: int = 8  # = pillar_heights x 2
    pillar_heights: int = 4
    select_visible: bool = True  # SCA computes only the queries each camera sees
    tsa_shift_both: bool = True  # BEVFormer's in-place shift: both TSA halves shifted (faithful); False = prev only
    num_tokens: int = 16
    latent_layers: int = 3
    world_model_layers: int = 2
    steps: int = 6
    num_commands: int = 3
    num_cams: int = 6
    dropout: float = 0.1
    cfc: bool = True  # the echo pass (EchoP); False = the SSR baseline
    echo_new_waypoint_queries: bool = True  # paper: "a new set of waypoint queries"; decoder shared
    echo_shared_world_model: bool = True  # the echo pass reuses MLN + self-attention + TokenFuser
    tokenlearner_faithful_view: bool = False  # SSR's raw-view quirk (for checkpoint parity)
    # Learning on short budgets (docs/why_the_planner_did_not_learn.md); the defaults are SSR's and the paper's.
    traj_norm: bool = False  # regress offsets standardised by the training set's statistics (False: metres, as SSR)
    can_bus_norm: bool = False  # standardise can_bus by the training set's statistics (False: raw, as BEVFormer)
    world_model_grad: float = 1.0  # share of the BEV losses' gradient that reaches the planner and the encoder
    # through the world model's inputs (S_t, the trajectory, B_t): 1 = SSR/EchoP as released, 0 = stop-gradient
    ego_in_head: bool = False  # VAD's ego_lcf_feat option: the waypoint regression MLP also reads the ego status
    # (EGO_STATUS_DIM: can_bus acceleration, rotation rate and velocity, ego_his_trajs, ego_lcf_feat; the ego-status
    # MLP's inputs but the command); False = SSR, whose head reads no ego status
    ego_dropout: float = 0.0  # training only: the probability per sample that the current frame's can_bus
    # embedding does not see the ego's motion (bev_encoder.EGO_MOTION) and, with ego_in_head, the head no ego
    # status, so that the plan cannot rest on ego status alone (the AD-MLP / BEV-Planner lesson); 0 = as released
    loss: LossWeights = field(default_factory=LossWeights)

    @property
    def padded_hw(self) -> tuple[int, int]:
        W, H = self.image_size
        return -(-H // 32) * 32, -(-W // 32) * 32


def paper() -> ModelConfig:
    """The published setting: ResNet-50, 640x360 (padded to 640x384), 100x100 BEV, 256 channels, 16 tokens."""
    return ModelConfig()


def tiny() -> ModelConfig:
    """A CPU-sized model for tests and the demo: ResNet-18 frozen (only the FPN trains) read at C3 (stride 8,
    16 x 8 cells per camera), 128x64 images, a 16x16 BEV, one layer per stage. 128 channels keep the ego status
    that can_bus_mlp's random features pass on at initialisation (a linear readout of the plan from its output:
    1.01 m val L2, 1.53 m at 32 channels). The short-budget flags (``config.SHORT_BUDGET``) are on; the paper
    preset keeps them off."""
    return ModelConfig(backbone=BackboneConfig(depth=18, out_channels=128, frozen_stages=4, out_stage=2), image_size=(128, 64), dim=128,
                       heads=4, ffn=256, bev_h=16, bev_w=16, encoder_layers=1, tsa_points=2, sca_points=4, pillar_heights=2,
                       num_tokens=8, latent_layers=1, world_model_layers=1, dropout=0.0,
                       traj_norm=True, can_bus_norm=True, world_model_grad=0.0)


PRESETS = {"paper": paper, "tiny": tiny}


class EchoP(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.backbone.out_channels != cfg.dim:
            raise ValueError(f"backbone.out_channels ({cfg.backbone.out_channels}) must equal dim ({cfg.dim})")
        self.cfg = cfg
        # Inference path.
        self.backbone = Backbone(cfg.backbone)
        self.encoder = BEVEncoder(cfg.dim, cfg.bev_h, cfg.bev_w, cfg.pc_range, cfg.encoder_layers, cfg.heads, cfg.ffn,
                                  cfg.tsa_points, cfg.sca_points, cfg.pillar_heights, cfg.num_cams, cfg.dropout,
                                  cfg.select_visible, cfg.tsa_shift_both, cfg.can_bus_norm)
        self.scene = SceneEncoder(cfg.dim, cfg.heads, cfg.ffn, cfg.num_tokens, cfg.latent_layers, cfg.num_commands,
                                  cfg.tokenlearner_faithful_view)
        self.waypoints = WaypointQueries(cfg.dim, cfg.num_commands, cfg.steps)
        self.decoder = WaypointDecoder(cfg.dim, cfg.heads, cfg.ffn, cfg.num_commands, cfg.steps, cfg.traj_norm,
                                       EGO_STATUS_DIM if cfg.ego_in_head else 0)
        # Training only: the world model (SSR) and, for EchoP, the echo pass's own parts.
        self.world = WorldModel(cfg.dim, cfg.heads, cfg.ffn, cfg.num_tokens, cfg.steps, cfg.world_model_layers)
        self.echo_waypoints = WaypointQueries(cfg.dim, cfg.num_commands, cfg.steps) if cfg.echo_new_waypoint_queries else None
        self.echo_world = None if cfg.echo_shared_world_model else WorldModel(
            cfg.dim, cfg.heads, cfg.ffn, cfg.num_tokens, cfg.steps, cfg.world_model_layers)
        self.appearance = GroundAppearance(cfg.dim) if cfg.loss.appearance > 0 else None
        self.drivable = DrivableHead(cfg.dim) if cfg.loss.drivable > 0 else None
        self.register_buffer("reverse", torch.tensor(REVERSED_COMMAND), persistent=False)

    TRAINING_ONLY = ("world", "echo_waypoints", "echo_world", "appearance", "drivable")

    # ------------------------------------------------------------------------------------------ stages
    def bev(self, img: torch.Tensor, lidar2img: torch.Tensor, can_bus: torch.Tensor,
            prev_bev: torch.Tensor | None, prev_exists: torch.Tensor | None = None,
            hide_motion: torch.Tensor | None = None) -> torch.Tensor:
        """img [B, N, 3, H, W], lidar2img [B, N, 4, 4], can_bus [B, 18], prev_bev [B, HW, C] or None,
        prev_exists [B] bool (None: all), hide_motion [B] bool (None: none; ``ego_dropout``) -> BEV [B, HW, C]."""
        return self.encoder(self.backbone(img), lidar2img, can_bus, img.shape[-2:], prev_bev, prev_exists, hide_motion)

    def plan(self, bev: torch.Tensor, cmd: torch.Tensor, queries: WaypointQueries,
             ego: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """BEV + command (+ the ego status [B, EGO_STATUS_DIM], required with ``ego_in_head``) -> all
        trajectories [B, N_c, N_t, 2] and the scene tokens S, S_pos [B, N_s, C]."""
        if self.cfg.ego_in_head and ego is None:
            raise ValueError("this model's head reads the ego status (model.ego_in_head): pass it (EchoP.ego_status)")
        s, s_pos = self.scene(bev, self.encoder.positional()[None], cmd)
        return self.decoder(queries, s, s_pos, ego if self.cfg.ego_in_head else None), s, s_pos

    def unknown_ego(self, bev: torch.Tensor) -> torch.Tensor | None:
        """The echo pass's ego status (``ego_in_head``): zeros, as unknown; the future frame's is not observed."""
        return bev.new_zeros(bev.shape[0], EGO_STATUS_DIM) if self.cfg.ego_in_head else None

    def ego_status(self, batch: dict, hide: torch.Tensor | None = None) -> torch.Tensor | None:
        """The head's ego status [B, EGO_STATUS_DIM] (``ego_in_head``; else None), zero for the samples ``hide``
        [B] marks: can_bus acceleration, rotation rate and velocity [7:16], ego_his_trajs [4], ego_lcf_feat [9]."""
        if not self.cfg.ego_in_head:
            return None
        ego = torch.cat([batch["can_bus"][:, -1, 7:16], batch["ego_his_trajs"].flatten(1), batch["ego_lcf_feat"]], -1)
        return ego if hide is None else ego.masked_fill(hide[:, None], 0.0)

    @torch.no_grad()
    def history_bev(self, img: torch.Tensor, lidar2img: torch.Tensor, can_bus: torch.Tensor,
                    prev_exists: torch.Tensor) -> torch.Tensor | None:
        """BEV of the history frames [B, Q-1, ...], frame by frame, in eval mode and without gradient; a frame
        whose ``prev_exists`` [B, Q-1] is False starts afresh (no previous BEV)."""
        if img.shape[1] == 0:
            return None
        was_training = self.training
        self.eval()
        prev = None
        for q in range(img.shape[1]):
            prev = self.bev(img[:, q], lidar2img[:, q], can_bus[:, q], prev, prev_exists[:, q])
        self.train(was_training)
        return prev

    @torch.no_grad()
    def future_bev_target(self, img, lidar2img, can_bus) -> torch.Tensor:
        """B_{t+1}: the future frame's BEV from the same encoder, eval mode, no previous BEV, detached."""
        was_training = self.training
        self.eval()
        out = self.bev(img, lidar2img, can_bus, None)
        self.train(was_training)
        return out

    # ------------------------------------------------------------------------------------------ forward
    def forward(self, batch: dict) -> dict:
        """Fig. 2. Returns ``traj`` [B, N_t, 2] (commanded mode) and ``trajs`` [B, N_c, N_t, 2]; in training
        also ``losses``, a dict of named terms and their weighted ``total``."""
        cmd = batch["ego_fut_cmd"].argmax(-1)  # [B]
        exists = batch["prev_exists"]  # [B, Q]: False at a scene start (BEVFormer's prev_bev_exists)
        prev_bev = self.history_bev(batch["img"][:, :-1], batch["lidar2img"][:, :-1], batch["can_bus"][:, :-1], exists[:, :-1])
        hide = None
        if self.training and self.cfg.ego_dropout > 0:  # the ego-status shortcut taken away for some samples
            hide = torch.rand(cmd.shape[0], device=cmd.device) < self.cfg.ego_dropout  # [B]
        bev = self.bev(batch["img"][:, -1], batch["lidar2img"][:, -1], batch["can_bus"][:, -1], prev_bev, exists[:, -1],
                       hide)  # B_t
        trajs, s, _ = self.plan(bev, cmd, self.waypoints, self.ego_status(batch, hide))
        traj = select_command(trajs, cmd)
        out = {"trajs": trajs, "traj": traj, "bev": bev}
        if not self.training:
            return out  # inference is the plain forward pass

        # Current -> Future: the world model predicts B_{t+1} from the planned trajectory.
        g = self.cfg.world_model_grad
        fut_pred = self.world(scale_grad(s, g), scale_grad(traj, g), original=scale_grad(bev, g))
        fut_target = self.future_bev_target(batch["future_img"], batch["future_lidar2img"], batch["future_can_bus"])
        w = self.cfg.loss
        losses = {"traj": trajectory_loss(trajs, batch["ego_fut_trajs"], cmd, batch["ego_fut_masks"]),
                  "futbev": _masked_mse(fut_pred, fut_target, batch["future_valid"])}

        # Future -> Current (the echo pass, EchoP only): reversed command, shared modules.
        if self.cfg.cfc:
            rev = self.reverse[cmd]
            echo_trajs, echo_s, _ = self.plan(fut_pred, rev, self.echo_waypoints or self.waypoints, self.unknown_ego(bev))
            world = self.echo_world or self.world
            cur_pred = world(echo_s, select_command(echo_trajs, rev), original=fut_pred)
            losses["curbev"] = F.mse_loss(cur_pred, bev.detach())
        # Label-free: the BEV reproduces what the cameras see on the ground (a departure; off as released).
        if self.appearance is not None:
            losses["appearance"] = self.appearance(bev, batch["img"][:, -1], batch["lidar2img"][:, -1], self.encoder.cell_centres(),
                                                   batch["lidar_height"], self.cfg.image_size)
        # Map supervision: the BEV says where the drivable area is (a departure; off as released).
        if self.drivable is not None:
            losses["drivable"] = self.drivable(bev, batch["drivable"])
        zero = torch.zeros((), device=bev.device)
        losses["total"] = (w.traj * losses["traj"] + w.futbev * losses["futbev"] + w.curbev * losses.get("curbev", zero)
                           + w.appearance * losses.get("appearance", zero) + w.drivable * losses.get("drivable", zero))
        out["losses"] = losses
        return out

    @torch.no_grad()
    def consistency(self, bev: torch.Tensor, cmd: torch.Tensor, ego: torch.Tensor | None = None) -> torch.Tensor:
        """The paper's temporal-consistency metric L_curbev [B] for any checkpoint, from the current BEV
        [B, HW, C] of a forward pass, the command [B] (and, with ``ego_in_head``, ``ego_status``): run the cycle
        Current -> Future -> Current without gradient and compare the echo with B_t. A model trained without CFC
        runs the echo with its own (forward) waypoint queries and world model."""
        trajs, s, _ = self.plan(bev, cmd, self.waypoints, ego)
        fut = self.world(s, select_command(trajs, cmd), original=bev)
        rev = self.reverse[cmd]
        queries = self.echo_waypoints if (self.cfg.cfc and self.echo_waypoints is not None) else self.waypoints
        echo_trajs, echo_s, _ = self.plan(fut, rev, queries, self.unknown_ego(bev))
        cur = (self.echo_world or self.world)(echo_s, select_command(echo_trajs, rev), original=fut)
        return ((cur - bev) ** 2).mean(dim=(1, 2))

    def prepare_for_inference(self, compile: bool = False, winograd: bool | None = None) -> EchoP:
        """Inference only, in place: BatchNorm folded into the backbone's convolutions, channels-last
        activations and, with ``winograd``, its wide 3x3 stride-1 convolutions as Winograd F(4x4, 3x3)
        (``Backbone.prepare_for_inference``), the BEV encoder's temporal self-attention with its share of the
        positional embedding computed once (``BEVEncoder.prepare_for_inference``); plans equal the trained
        model's to float rounding. ``winograd`` None: on where the model's weights are on the CPU and it is not
        compiled (on a GPU, cuDNN picks its own algorithms; inductor does not keep the strided views its tiles
        are read through).
        Deformable attention picks its fast path by itself.

        ``compile``: the backbone and the BEV encoder also go through ``torch.compile`` (inductor) with their
        weights frozen into the graphs (``freezing``: oneDNN's prepacked convolutions and matmuls, fused
        elementwise ops). It pays once the one-off compile (about a minute per input shape and history case on
        2 CPU threads; it needs a C++ compiler) is spread over many frames; ``benchmarks.bench_model``
        measures both. Frozen weights: never change the weights of a compiled model."""
        self.eval()
        if winograd is None:
            winograd = next(self.backbone.parameters()).device.type == "cpu" and not compile
        elif winograd and compile:
            raise ValueError("prepare_for_inference: winograd and compile do not go together (inductor does not "
                             "keep the strided views the Winograd tiles are read through); pick one")
        self.backbone.prepare_for_inference(winograd=winograd)
        self.encoder.prepare_for_inference()
        if compile:
            for module in (self.backbone, self.encoder):
                module.compile(options={"freezing": True})
        return self

    def parameter_counts(self) -> dict[str, int]:
        training_only = sum(p.numel() for name in self.TRAINING_ONLY if getattr(self, name) is not None
                            for p in getattr(self, name).parameters())
        total = sum(p.numel() for p in self.parameters())
        return {"params_inference": total - training_only, "params_training_only": training_only, "params_total": total}


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """``x`` in the forward pass; its gradient multiplied by ``scale`` in the backward pass (0: detached)."""
    if scale == 1.0:
        return x
    return x.detach() if scale == 0.0 else x * scale + x.detach() * (1.0 - scale)


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """MSE over the samples whose future frame exists (mean over B_valid * HW * C); 0 when none does."""
    if not bool(valid.any()):
        return pred.sum() * 0.0
    return F.mse_loss(pred[valid], target[valid])


def build(preset: str, **overrides) -> EchoP:
    if preset not in PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; choose from {', '.join(PRESETS)}")
    return EchoP(replace(PRESETS[preset](), **overrides))
