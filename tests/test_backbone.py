"""The image backbone: shapes, frozen parts, local pretrained weights."""

from __future__ import annotations

import pytest
import torch
import torchvision

from echop.model.backbone import Backbone, BackboneConfig


def test_shapes_and_frozen_parts():
    torch.manual_seed(0)
    net = Backbone(BackboneConfig(depth=18, out_channels=32)).train()
    x = torch.randn(2, 6, 3, 64, 96)
    bn = net.layers[2][0].bn1
    before = bn.running_mean.clone()
    y = net(x)
    assert y.shape == (2, 6, 32, 2, 3)
    assert torch.equal(bn.running_mean, before)  # BN statistics frozen in train mode
    y.mean().backward()
    assert all(p.grad is None for p in net.stem.parameters()) and all(p.grad is None for p in net.layers[0].parameters())
    assert net.layers[3][0].conv1.weight.grad is not None and net.fpn.weight.grad is not None
    assert not any(p.requires_grad for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d) for p in m.parameters())


def test_pretrained_weights_from_a_local_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="loads ImageNet weights from a local file only"):
        Backbone(BackboneConfig(depth=18, pretrained=str(tmp_path / "resnet18.pth")))
    ref = torchvision.models.resnet18(weights=None)
    torch.save(ref.state_dict(), tmp_path / "resnet18.pth")
    net = Backbone(BackboneConfig(depth=18, pretrained=str(tmp_path / "resnet18.pth")))
    assert torch.equal(net.stem[0].weight, ref.conv1.weight)
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision resnet18 state dict"):
        Backbone(BackboneConfig(depth=18, pretrained=str(tmp_path / "bad.pth")))
