"""``echop train``: AdamW, warm-up + per-epoch cosine, gradient clipping, EMA, checkpoints with exact
resume, non-finite-loss handling, TensorBoard, DDP through ``torchrun`` (gloo on CPU, NCCL on GPU).

Run directory: ``config.json``, ``tb/`` (TensorBoard events), ``checkpoints/step_NNNNNNN.pt``
(the last ``keep_last``) and ``checkpoints/best.pt``. "Best" is the lowest epoch-mean training
trajectory loss until the evaluation command provides a validation metric.
"""

from __future__ import annotations

import json
import math
import os
import random
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from . import __version__
from .checkpoint import CheckpointError, build_model, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .config import TrainConfig, from_dict
from .errors import EchopError
from .data.dataset import PlanningDataset, SkippedSamples, collate, repeat_by_command, subset_indices
from .data.drivable import DrivableArea
from .data.infos import load_train_infos
from .model.echop import EchoP


class NonFiniteLoss(EchopError, RuntimeError):
    pass


def lr_factor(step: int, epoch: int, cfg) -> float:
    """mmcv's CosineAnnealing (by epoch, min_lr_ratio) with a linear warm-up over iterations from warmup_ratio."""
    o = cfg.optim
    cos = o.min_lr_ratio + (1 - o.min_lr_ratio) * (1 + math.cos(math.pi * epoch / o.epochs)) / 2
    if step < o.warmup_iters:
        return cos * (o.warmup_ratio + (1 - o.warmup_ratio) * step / o.warmup_iters)
    return cos


class SkipFirst(Sampler):
    """The sampler's order with its first ``skip`` indices left out (resuming inside an epoch)."""

    def __init__(self, sampler: Sampler, skip: int):
        self.sampler, self.skip = sampler, skip

    def __iter__(self):
        it = iter(self.sampler)
        for _ in range(self.skip):
            next(it, None)
        return it

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


def shard_sampler(size: int, world: int, rank: int, seed: int, epoch: int) -> DistributedSampler:
    """This rank's share of an epoch's shuffled order: under DDP the ranks' shards are disjoint, and step k
    of rank r takes the sample that position k * world + r of one process's order holds."""
    sampler = DistributedSampler(range(size), num_replicas=world, rank=rank, shuffle=True, seed=seed)
    sampler.set_epoch(epoch)
    return sampler


def set_training_stats(model: EchoP, dataset: PlanningDataset) -> None:
    """The normalising statistics that ``model.traj_norm`` and ``model.can_bus_norm`` ask for, from the
    training samples: GT offsets per command and step, and the current frame's can_bus (as the training
    queue makes it)."""
    from .model.planner import offset_stats

    indices = list(dict.fromkeys(dataset.indices))  # each sample once (``command_repeat`` repeats some)
    infos = [dataset.infos[i] for i in indices]
    if model.cfg.traj_norm:
        model.decoder.set_offset_stats(*offset_stats([i["gt_ego_fut_trajs"] for i in infos], [i["gt_ego_fut_masks"] for i in infos],
                                                     [int(np.argmax(i["gt_ego_fut_cmd"])) for i in infos]))
    if model.cfg.can_bus_norm:
        rng = np.random.default_rng(0)
        cans = torch.tensor(np.stack([dataset.queue_can_bus(dataset.queue_indices(i, rng))[-1] for i in indices]))
        model.encoder.set_can_bus_stats(cans.mean(0).float(), cans.std(0).clamp(min=MIN_CAN_BUS_STD).float())


MIN_CAN_BUS_STD = 1e-2  # floor for entries that barely vary in the training set (z, roll, pitch)


def param_groups(model: nn.Module, cfg: TrainConfig) -> list[dict]:
    backbone = [p for p in model.backbone.parameters() if p.requires_grad] if hasattr(model, "backbone") else []
    ids = {id(p) for p in backbone}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in ids]
    o = cfg.optim
    return [{"params": backbone, "lr": o.lr * o.backbone_lr_mult, "base_lr": o.lr * o.backbone_lr_mult},
            {"params": rest, "lr": o.lr, "base_lr": o.lr}]


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def train(cfg: TrainConfig, resume: str | None = None, log=print) -> dict:
    """Train; returns a summary (steps, last losses, checkpoint paths). Works under ``torchrun``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    state = None
    if resume:
        state = load_checkpoint(resume)
        saved = from_dict(state["config"])
        if asdict(saved.model) != asdict(cfg.model) or saved.planner != cfg.planner:
            raise CheckpointError(f"checkpoint {resume} was trained with another model config; "
                                  f"resume with the config saved inside it (see {Path(resume).parent.parent}/config.json)")
    random.seed(cfg.seed), np.random.seed(cfg.seed), torch.manual_seed(cfg.seed)
    infos, meta = load_train_infos(cfg.train_infos)
    model = build_model(cfg).to(device)
    drivable = (DrivableArea(meta.get("dataroot"), model.encoder.cell_centres().cpu().numpy())
                if isinstance(model, EchoP) and cfg.model.loss.drivable > 0 else None)
    indices = subset_indices(infos, cfg.subset)
    if cfg.command_repeat:
        indices = repeat_by_command(infos, indices)
    dataset = PlanningDataset(infos, cfg.data, train=True, seed=cfg.seed, indices=indices, drivable=drivable)
    if isinstance(model, EchoP):  # normalising statistics of a fresh run (a resumed one loads them with the weights)
        set_training_stats(model, dataset)
        model.backbone.cache_trunk(cfg.trunk_cache)
    ema = build_model(cfg).to(device).eval()
    ema.load_state_dict(model.state_dict())
    for p in ema.parameters():
        p.requires_grad_(False)
    # foreach: one kernel per step for all the tensors (PyTorch's default on GPUs; on the CPU it defaults to a loop over
    # them, which gives the same numbers bit for bit and took a fifth of a tiny training step)
    opt = torch.optim.AdamW(param_groups(model, cfg), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, foreach=True)
    use_amp = device.type == "cuda" and cfg.amp != "none"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and cfg.amp == "fp16")
    step, epoch, in_epoch, best = 0, 0, 0, math.inf
    if state is not None:
        model.load_state_dict(state["model"]), ema.load_state_dict(state["ema"]), opt.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        step, epoch, in_epoch, best = state["step"], state["epoch"], state["step_in_epoch"], state["best"]
        set_rng_state(state["rng"])
    net = nn.parallel.DistributedDataParallel(model, find_unused_parameters=True) if world > 1 else model
    run = Path(cfg.run_dir)
    ckpt_dir = run / "checkpoints"
    writer = None
    if rank == 0:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        (run / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run / "tb"))
    skipped, nonfinite, history = SkippedSamples(), 0, []

    def checkpoint(name: str) -> Path:
        path = ckpt_dir / name
        save_checkpoint(path, {"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(),
                               "scaler": scaler.state_dict(), "rng": rng_state(), "step": step, "epoch": epoch,
                               "step_in_epoch": in_epoch, "best": best, "config": asdict(cfg), "code_version": __version__})
        if name.startswith("step_"):
            for old in sorted(ckpt_dir.glob("step_*.pt"))[: -cfg.keep_last]:
                old.unlink()
        return path

    from tqdm import tqdm

    done = False
    while epoch < cfg.optim.epochs and not done:
        sampler = shard_sampler(len(dataset), world, rank, cfg.seed, epoch)
        dataset.set_epoch(epoch)
        loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=SkipFirst(sampler, in_epoch * cfg.batch_size),
                            num_workers=cfg.workers, collate_fn=collate, pin_memory=device.type == "cuda", drop_last=True,
                            generator=torch.Generator().manual_seed(cfg.seed + epoch))  # keeps the global RNG untouched
        epoch_traj = []
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.optim.epochs}", disable=rank != 0, dynamic_ncols=True)
        for batch in bar:
            skipped.update(batch)
            if "img" not in batch:  # every sample of the batch was corrupt (data.on_corrupt=skip)
                in_epoch += 1
                continue
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * lr_factor(step, epoch, cfg)
            net.train()
            with torch.autocast(device.type, dtype=torch.bfloat16 if cfg.amp == "bf16" else torch.float16, enabled=use_amp):
                losses = net(_to(batch, device))["losses"]
            total = losses["total"]
            if not torch.isfinite(total):
                nonfinite += 1
                warnings.warn(f"non-finite loss ({float(total.detach())}) at step {step}, samples {batch['token']}: step skipped")
                if nonfinite >= cfg.max_nonfinite:
                    raise NonFiniteLoss(f"{nonfinite} non-finite losses in a row (last samples {batch['token']}); "
                                        f"stopping. The last good checkpoint in {ckpt_dir} is intact")
                opt.zero_grad(set_to_none=True)
                in_epoch += 1
                continue
            nonfinite = 0
            opt.zero_grad(set_to_none=True)
            scaler.scale(total).backward()
            scaler.unscale_(opt)
            nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            scaler.step(opt)
            scaler.update()
            with torch.no_grad():
                for e, p in zip(ema.parameters(), model.parameters()):
                    e.lerp_(p, 1 - cfg.optim.ema_decay)
                for e, b in zip(ema.buffers(), model.buffers()):
                    e.copy_(b)
            step, in_epoch = step + 1, in_epoch + 1
            values = {k: float(v.detach()) for k, v in losses.items()}
            history.append(values)
            epoch_traj.append(values["traj"])
            if rank == 0:
                bar.set_postfix({k: f"{v:.3f}" for k, v in values.items()})
                if step % cfg.log_every == 0 or step == 1:
                    for k, v in values.items():
                        writer.add_scalar(f"loss/{k}", v, step)
                    writer.add_scalar("lr", opt.param_groups[1]["lr"], step)
                if cfg.save_every and step % cfg.save_every == 0:
                    checkpoint(f"step_{step:07d}.pt")
            if cfg.max_steps and step >= cfg.max_steps:
                done = True
                break
        if not done:
            epoch, in_epoch = epoch + 1, 0
            mean_traj = float(np.mean(epoch_traj)) if epoch_traj else math.inf
            if rank == 0:
                if mean_traj < best:
                    best = mean_traj
                    checkpoint("best.pt")
                checkpoint(f"step_{step:07d}.pt")
    last = None
    if rank == 0:
        last = checkpoint(f"step_{step:07d}.pt")
        writer.close()
        log(skipped.report())
    return {"steps": step, "epoch": epoch, "losses": history, "last_checkpoint": str(last) if last else None,
            "skipped": list(skipped.tokens)}
