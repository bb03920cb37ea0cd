"""Image backbone: a torchvision ResNet whose C5 feeds a one-level FPN (SSR's configuration; ``out_stage``
picks an earlier, finer stage instead).

Frozen as in SSR (spec architecture.md section 3): the stem and layer1 get no gradient (``frozen_stages``
= 1), and every BatchNorm is frozen (no gradient, always evaluation statistics).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import torch
import torchvision
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .winograd import use_winograd

STAGE_CHANNELS = {18: (64, 128, 256, 512), 34: (64, 128, 256, 512), 50: (256, 512, 1024, 2048), 101: (256, 512, 1024, 2048)}


@dataclass(frozen=True)
class BackboneConfig:
    depth: int = 50  # ResNet-18/34/50/101
    out_channels: int = 256
    pretrained: str | None = None  # path to a torchvision ImageNet state dict, e.g. resnet50-19c8e357.pth
    frozen_stages: int = 1  # stem + the first N ResNet stages get no gradient (mmdet's knob; SSR: 1, all 4: only the FPN trains)
    out_stage: int = 4  # the ResNet stage whose output feeds the FPN: 4 = C5, stride 32 (SSR); 3 = C4, stride 16;
    # 2 = C3, stride 8. Stages past it are not built.

    @property
    def stride(self) -> int:
        """The feature map's stride in input pixels."""
        return 4 * 2 ** (self.out_stage - 1)


class Backbone(nn.Module):
    """[B, N, 3, H, W] normalised images -> [B, N, C, H/s, W/s] features, s = ``cfg.stride`` (32 for C5)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        if cfg.depth not in STAGE_CHANNELS:
            raise ValueError(f"backbone.depth must be one of {sorted(STAGE_CHANNELS)}, got {cfg.depth}")
        if not 1 <= cfg.out_stage <= 4:
            raise ValueError(f"backbone.out_stage must be 1..4, got {cfg.out_stage}")
        resnet = getattr(torchvision.models, f"resnet{cfg.depth}")(weights=None)
        if cfg.pretrained:
            path = Path(cfg.pretrained)
            if not path.is_file():
                raise FileNotFoundError(
                    f"backbone.pretrained={path} does not exist. echop loads ImageNet weights from a local file only: "
                    f"download torchvision's resnet{cfg.depth} weights (e.g. https://download.pytorch.org/models/"
                    f"resnet50-19c8e357.pth) on a machine with internet, copy the file here and pass its path, "
                    f"or set backbone.pretrained=null to train from scratch")
            state = torch.load(path, map_location="cpu", weights_only=True)
            missing, unexpected = resnet.load_state_dict(state, strict=False)
            if [k for k in missing if not k.startswith("fc.")] or unexpected:
                raise ValueError(f"{path} is not a torchvision resnet{cfg.depth} state dict "
                                 f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool)
        self.layers = nn.Sequential(*(resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4)[: cfg.out_stage])
        self.lateral = nn.Conv2d(STAGE_CHANNELS[cfg.depth][cfg.out_stage - 1], cfg.out_channels, 1)
        self.fpn = nn.Conv2d(cfg.out_channels, cfg.out_channels, 3, padding=1)
        for conv in (self.lateral, self.fpn):
            nn.init.xavier_uniform_(conv.weight)
            nn.init.zeros_(conv.bias)
        if not 0 <= cfg.frozen_stages <= 4:
            raise ValueError(f"backbone.frozen_stages must be 0..4, got {cfg.frozen_stages}")
        for module in (self.stem, *self.layers[: cfg.frozen_stages]):
            for p in module.parameters():
                p.requires_grad_(False)
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                for p in m.parameters():
                    p.requires_grad_(False)
        self.inference_only, self.channels_last = False, False
        self.trunk_cache: OrderedDict[bytes, torch.Tensor] | None = None  # set by cache_trunk
        self.trunk_cache_size = 0

    @property
    def trunk_frozen(self) -> bool:
        """Whether the ResNet trunk (stem and stages) gets no gradient: only the FPN trains."""
        return not any(p.requires_grad for p in (*self.stem.parameters(), *self.layers.parameters()))

    def cache_trunk(self, size: int) -> None:
        """Memoise the trunk's output per frame (the six images of one sample), the ``size`` most recently used
        frames. A keyframe enters three consecutive temporal queues (as history twice, as the current frame
        once) and, in training, one more as the world model's future frame, and its images are the same each
        time (decoded from the same bytes), so are the trunk's features: each frame's trunk runs once. Only the
        current frame of a training step (training mode) may be augmented: it is looked up but never stored.
        Exact while the trunk does not change: refused for a trunk that trains. Keyed by the bytes of the images."""
        if not (self.trunk_frozen or self.inference_only):
            raise ValueError("cache_trunk: the trunk trains (backbone.frozen_stages < 4), so its features change "
                             "with every step; a cache would serve stale ones")
        self.trunk_cache, self.trunk_cache_size = (OrderedDict(), size) if size > 0 else (None, 0)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """[B*N, 3, H, W] -> [B*N, C_stage, H/s, W/s]."""
        return self.layers(self.stem(x))

    def cached_trunk(self, images: torch.Tensor) -> torch.Tensor:
        """The trunk of [B, N, 3, H, W] through the cache, frame by frame -> [B*N, C_stage, H/s, W/s]."""
        cache = self.trunk_cache
        keys = [hashlib.sha1(frame.detach().contiguous().cpu().numpy().tobytes()).digest() + bytes(str(tuple(frame.shape)), "ascii")
                for frame in images]
        feats = []
        for frame, k in zip(images, keys):  # one frame at a time: its features do not depend on the rest of the batch
            if k in cache:
                cache.move_to_end(k)
                feats.append(cache[k])
                continue
            feats.append(self.trunk(frame.contiguous(memory_format=torch.channels_last) if self.channels_last else frame))
            if not self.training:  # (an augmented training frame never comes back)
                cache[k] = feats[-1]
        feats = torch.cat(feats)
        while len(cache) > self.trunk_cache_size:
            cache.popitem(last=False)
        return feats

    def prepare_for_inference(self, channels_last: bool = True, winograd: bool = False) -> None:
        """Inference only, in place: fold every (frozen) BatchNorm into the convolution before it and, with
        ``channels_last``, keep the activations NHWC, the layout oneDNN's convolutions run fastest in; with
        ``winograd``, the 3x3 stride-1 convolutions of 128 channels or more run as Winograd F(4x4, 3x3)
        (``winograd.py``; for the CPU). The outputs equal the unfolded backbone's to float rounding; its state
        dict no longer loads into it."""
        self.eval()
        for module in self.modules():
            pairs = [(f"conv{k}", f"bn{k}") for k in (1, 2, 3)]
            if isinstance(module, nn.Sequential) and len(module) >= 2 and isinstance(module[1], nn.BatchNorm2d):
                pairs.append(("0", "1"))  # the stem and the downsample shortcuts
            for conv_name, bn_name in pairs:
                conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
                    setattr(module, bn_name, nn.Identity())
        if winograd:
            use_winograd(self)
        if channels_last:
            self.to(memory_format=torch.channels_last)
        self.inference_only, self.channels_last = True, channels_last

    def train(self, mode: bool = True) -> Backbone:
        if mode and self.inference_only:
            raise RuntimeError("this backbone was prepared for inference (batch norm folded): build a fresh model to train")
        super().train(mode)
        for m in self.modules():  # frozen BN: always the running statistics
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B, N = images.shape[:2]
        if self.trunk_cache is not None:
            x = self.cached_trunk(images)  # [B*N, C_stage, H/s, W/s]
        else:
            x = images.flatten(0, 1)
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            x = self.trunk(x)
        x = self.fpn(self.lateral(x))  # [B*N, C, H/s, W/s]
        return x.view(B, N, *x.shape[1:])

