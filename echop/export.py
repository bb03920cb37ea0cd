"""``echop export``: the inference path of a checkpoint as an ONNX graph (checked with onnxruntime) or a
``torch.export`` program.

The exported step is one frame of the deployed loop (BEVFormer's test mode): six images, their lidar2img,
the can_bus (with the deltas to the previous frame), the previous BEV with a flag saying whether it exists
(False at a scene start: it is then ignored) and the command index in; the commanded trajectory (per-step
offsets, LiDAR frame), all command modes and the BEV (the next step's previous BEV) out:

    img [1, 6, 3, H, W], lidar2img [1, 6, 4, 4], can_bus [1, 18], prev_bev [1, HW, C], prev_exists [1] bool,
    command [1] int64  ->  traj [1, N_t, 2], trajs [1, N_c, N_t, 2], bev [1, HW, C]

In the graph, deformable attention is the ``grid_sample`` formulation (ONNX ``GridSample``) and spatial
cross-attention takes all BEV queries per camera, masked, instead of the data-dependent visible subset; both
compute the same numbers as the eager model. The check runs real samples of an infos file through
``PlanningDataset`` and compares onnxruntime with PyTorch.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .checkpoint import load_model
from .config import TrainConfig
from .errors import InputError
from .model.echop import EchoP
from .model.planner import select_command

FORMATS = ("onnx", "torch-export")
INPUTS = ("img", "lidar2img", "can_bus", "prev_bev", "prev_exists", "command")
OUTPUTS = ("traj", "trajs", "bev")


class ExportError(InputError):
    """A checkpoint or an argument ``echop export`` cannot use; the message says what to change."""


class InferenceStep(nn.Module):
    """One frame of EchoP's inference: the plain forward pass of Fig. 2 without the training branch."""

    def __init__(self, model: EchoP):
        super().__init__()
        self.model = model

    def forward(self, img, lidar2img, can_bus, prev_bev, prev_exists, command):
        bev = self.model.bev(img, lidar2img, can_bus, prev_bev, prev_exists)  # [1, HW, C]
        trajs, _, _ = self.model.plan(bev, command, self.model.waypoints)  # [1, N_c, N_t, 2]
        return select_command(trajs, command), trajs, bev


def step_inputs(model: EchoP, batch: dict, prev_bev: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """The exported step's inputs for the current frame of a collated eval batch (batch 1); ``prev_bev``
    None means none exists (zeros, flagged False)."""
    cfg = model.cfg
    exists = batch["prev_exists"][:, -1] & (prev_bev is not None)
    prev = prev_bev if prev_bev is not None else torch.zeros(1, cfg.bev_h * cfg.bev_w, cfg.dim)
    return (batch["img"][:, -1], batch["lidar2img"][:, -1], batch["can_bus"][:, -1], prev, exists,
            batch["ego_fut_cmd"].argmax(-1))


def example_inputs(model: EchoP) -> tuple[torch.Tensor, ...]:
    cfg = model.cfg
    H, W = cfg.padded_hw
    g = torch.Generator().manual_seed(0)
    return (torch.randn(1, cfg.num_cams, 3, H, W, generator=g), torch.eye(4).repeat(1, cfg.num_cams, 1, 1),
            torch.zeros(1, 18), torch.randn(1, cfg.bev_h * cfg.bev_w, cfg.dim, generator=g), torch.tensor([True]),
            torch.tensor([2]))


def load_for_export(checkpoint: str, weights: str = "ema") -> tuple[EchoP, TrainConfig]:
    """The camera model of ``checkpoint``, prepared for inference with its convolutions kept as convolutions
    (no Winograd: an ONNX runtime picks its own convolution algorithms), and its training config."""
    model, cfg = load_model(checkpoint, weights, inference=False)
    if not isinstance(model, EchoP):
        raise ExportError(f"{checkpoint} holds a {type(model).__name__}, not a camera model (EchoP/SSR): only those "
                          f"are exported")
    if cfg.model.ego_in_head:
        raise ExportError(f"{checkpoint} was trained with model.ego_in_head=true, whose head reads the ego status; the "
                          f"exported step takes no ego status as input: export a model trained without it")
    return model.prepare_for_inference(winograd=False), cfg


def export(model: EchoP, out: str, fmt: str = "onnx", opset: int = 18) -> Path:
    """Write the inference step of ``model`` (from :func:`load_for_export`) to ``out`` (``.onnx`` or ``.pt2``);
    returns the path."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown --format {fmt!r}; choose from {', '.join(FORMATS)}")
    step, args = InferenceStep(model).eval(), example_inputs(model)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".partial-{path.name}")
    for name in ("onnxscript", "onnx_ir"):  # their optimiser logs every op it leaves unfolded
        logging.getLogger(name).setLevel(logging.ERROR)
    with torch.no_grad():
        if fmt == "onnx":
            program = torch.onnx.export(step, args, input_names=list(INPUTS), output_names=list(OUTPUTS),
                                        opset_version=opset, dynamo=True, verbose=False)
            program.save(str(tmp))
        else:
            torch.export.save(torch.export.export(step, args), str(tmp))
    tmp.replace(path)  # a failed export leaves an earlier file untouched
    return path


def check_onnx(onnx_path: str, model: EchoP, cfg: TrainConfig, infos_path: str, samples: int = 8,
               threads: int = 2) -> dict:
    """Run ``samples`` consecutive val samples through onnxruntime (CPU) and PyTorch, each frame fed the
    previous frame's BEV from its own runtime as a deployment would (none at a scene start); returns the max
    abs differences and the latencies."""
    import onnxruntime as ort

    from .data.dataset import PlanningDataset, collate
    from .data.infos import load_infos

    step = InferenceStep(model).eval()
    infos, _ = load_infos(infos_path)
    if not infos:
        raise ExportError(f"{infos_path} holds no samples to check the export on")
    ds = PlanningDataset(infos, cfg.data, train=False, seed=cfg.seed, indices=list(range(min(samples, len(infos)))))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
    worst = {name: 0.0 for name in OUTPUTS}
    prev_torch = prev_ort = None
    times = {"torch_s": [], "onnxruntime_s": []}
    last_scene = None
    for k in range(len(ds)):
        batch = collate([ds[k]])
        if batch["scene_token"][0] != last_scene:
            prev_torch = prev_ort = None  # a new scene: no previous BEV
        last_scene = batch["scene_token"][0]
        t_in = step_inputs(model, batch, prev_torch)
        o_in = step_inputs(model, batch, prev_ort)
        t0 = time.perf_counter()
        with torch.inference_mode():
            t_out = [t.numpy() for t in step(*t_in)]
        times["torch_s"].append(time.perf_counter() - t0)
        feed = {name: v.numpy() for name, v in zip(INPUTS, o_in)}
        t0 = time.perf_counter()
        o_out = session.run(list(OUTPUTS), feed)
        times["onnxruntime_s"].append(time.perf_counter() - t0)
        for name, a, b in zip(OUTPUTS, t_out, o_out):
            worst[name] = max(worst[name], float(np.abs(a - b).max()))
        prev_torch, prev_ort = torch.from_numpy(t_out[2]), torch.from_numpy(o_out[2])
    return {"samples": len(ds), "max_abs_diff": {f"{k}{' (m)' if 'traj' in k else ''}": v for k, v in worst.items()},
            "median_latency_s": {k: round(float(np.median(v)), 4) for k, v in times.items()}}


def run_export(args) -> int:
    if args.check and args.format != "onnx":
        raise ExportError("--check runs onnxruntime: it needs --format onnx")
    model, cfg = load_for_export(args.checkpoint, args.weights)
    path = export(model, args.out, args.format, args.opset)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    if args.check:
        report = check_onnx(str(path), model, cfg, args.check, args.check_samples)
        print(json.dumps(report, indent=1))
    return 0
