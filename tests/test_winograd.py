import pytest
import torch
import torch.nn.functional as F
from torch import nn

from echop.model.backbone import Backbone, BackboneConfig
from echop.model.winograd import MIN_CHANNELS, WinogradConv2d, eligible, use_winograd


@pytest.mark.parametrize("C, H, W", [(MIN_CHANNELS, 12, 20), (MIN_CHANNELS, 13, 22), (MIN_CHANNELS, 1, 5), (3, 6, 9)])
def test_winograd_equals_the_convolution_in_float64(C, H, W):
    """Against the float64 direct convolution, at map sizes that are and are not multiples of the 4x4 output
    tile (the last tiles are cropped) and on two images (their tiles share one strided view)."""
    torch.manual_seed(0)
    conv = nn.Conv2d(C, 160, 3, padding=1)
    x = torch.randn(2, C, H, W)
    exact = F.conv2d(x.double(), conv.weight.double(), conv.bias.double(), padding=1)
    with torch.no_grad():
        out = WinogradConv2d(conv)(x)
    assert out.shape == exact.shape
    scale = exact.abs().max().item()
    err = (out.double() - exact).abs().max().item()
    assert err <= 2e-5 * scale, (err, scale)
    # float32 rounding of the products (their magnitudes summed), amplified by the tile transforms: measured 4-14 eps.
    # Not against the direct float32 convolution's own error, which depends on the CPU's kernels: 0.3-0.9 eps on an
    # AVX-512 Zen 4, where a bound of 20x that failed.
    magnitude = F.conv2d(x.double().abs(), conv.weight.double().abs(), conv.bias.double().abs(), padding=1).max().item()
    assert err <= 64 * torch.finfo(torch.float32).eps * magnitude, (err, magnitude)


def test_winograd_takes_any_layout_and_no_bias():
    torch.manual_seed(0)
    conv = nn.Conv2d(MIN_CHANNELS, MIN_CHANNELS, 3, padding=1, bias=False)
    x = torch.randn(1, MIN_CHANNELS, 9, 7)
    with torch.no_grad():
        want = conv(x)
        for inp in (x, x.contiguous(memory_format=torch.channels_last), x.transpose(2, 3).contiguous().transpose(2, 3)):
            torch.testing.assert_close(WinogradConv2d(conv)(inp), want, atol=1e-4, rtol=0)


def test_only_3x3_stride_1_padding_1_convolutions_are_eligible():
    C = 8
    assert eligible(nn.Conv2d(C, C, 3, padding=1))
    for conv in (nn.Conv2d(C, C, 3, padding=1, stride=2), nn.Conv2d(C, C, 1), nn.Conv2d(C, C, 3),
                 nn.Conv2d(C, C, 3, padding=2, dilation=2), nn.Conv2d(C, C, 3, padding=1, groups=2),
                 nn.Conv2d(C, C, 3, padding=1, padding_mode="reflect"), nn.Linear(C, C)):
        assert not eligible(conv)
    with pytest.raises(ValueError, match="3x3 stride-1"):
        WinogradConv2d(nn.Conv2d(C, C, 3, padding=1, stride=2))


def test_backbone_with_winograd_keeps_its_features():
    """ResNet-18: the stride-1 3x3 convolutions of layers 2-4 and the FPN's are swapped (layer 1's 64
    channels stay direct); the features equal the direct backbone's."""
    torch.manual_seed(0)
    direct = Backbone(BackboneConfig(depth=18, out_channels=128)).eval()
    fast = Backbone(BackboneConfig(depth=18, out_channels=128)).eval()
    fast.load_state_dict(direct.state_dict())
    direct.prepare_for_inference()
    fast.prepare_for_inference(winograd=True)
    swapped = [n for n, m in fast.named_modules() if isinstance(m, WinogradConv2d)]
    # layer2-4: 3 of the 4 3x3 convolutions of each stage have stride 1, plus the FPN's
    assert len(swapped) == 3 * 3 + 1 and not any(n.startswith("layers.0") for n in swapped)
    images = torch.randn(1, 2, 3, 64, 96)
    with torch.no_grad():
        want, got = direct(images), fast(images)
    assert (got - want).abs().max() <= 1e-5 * want.abs().max()


def test_use_winograd_replaces_the_wide_eligible_convolutions_at_any_depth():
    C = MIN_CHANNELS
    seq = nn.Sequential(nn.Conv2d(C, C, 3, padding=1), nn.ReLU(), nn.Sequential(nn.Conv2d(C, C, 3, padding=1)),
                        nn.Conv2d(C // 2, C, 3, padding=1), nn.Conv2d(C, C, 3, padding=1, stride=2))
    assert use_winograd(seq) == 2
    assert isinstance(seq[0], WinogradConv2d) and isinstance(seq[2][0], WinogradConv2d)
    assert type(seq[3]) is nn.Conv2d and type(seq[4]) is nn.Conv2d  # too narrow; strided


def test_model_uses_winograd_on_the_cpu_unless_compiled_or_told_not_to():
    from echop.model.echop import build

    count = lambda model: sum(isinstance(m, WinogradConv2d) for m in model.modules())
    assert count(build("tiny").prepare_for_inference()) == 4  # on the CPU by default (layer2's three and the FPN's)
    assert count(build("tiny").prepare_for_inference(winograd=False)) == 0
    with pytest.raises(ValueError, match="winograd and compile"):
        build("tiny").prepare_for_inference(compile=True, winograd=True)
