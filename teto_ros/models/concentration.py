"""ConcentrationNet (TETO appendix): B-bin event stack -> 3-channel image-like representation.

A U-Net with base 16 channels: an initial block (B -> 16), three stages of 2x2 average
pooling + block (16 -> 32 -> 64 -> 128), a mirrored decoder (bilinear x2 upsampling,
concatenation with the skip, block: 128+64 -> 64, 64+32 -> 32, 32+16 -> 16) and a final
1x1 convolution to 3 channels. Every block is three Conv3x3-BatchNorm-LeakyReLU(0.1).
Weights are Kaiming-normal initialised (LeakyReLU gain), biases zero, BN (1, 0).

H and W must be multiples of 8 (TETO pads its input to multiples of 64 first).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ConcentrationNet", "ConvBlock", "concentration_param_count"]


class ConvBlock(nn.Sequential):
    """Three Conv3x3(no bias)-BatchNorm-LeakyReLU(0.1) layers."""

    def __init__(self, cin: int, cout: int) -> None:
        layers = []
        for k in range(3):
            layers += [
                nn.Conv2d(cin if k == 0 else cout, cout, kernel_size=3, padding=1, bias=False),
                nn.BatchNorm2d(cout),
                nn.LeakyReLU(0.1, inplace=True),
            ]
        super().__init__(*layers)


class ConcentrationNet(nn.Module):
    """The ConcentrationNet U-Net (module docstring).

    Args:
        in_channels: event-stack bins B.
        base: channels of the first block (the paper: 16).
        out_channels: output channels (3: an image for the AllTracker encoder).
    """
    def __init__(self, in_channels: int = 10, base: int = 16, out_channels: int = 3) -> None:
        super().__init__()
        c1, c2, c3, c4 = base, 2 * base, 4 * base, 8 * base
        self.in_channels = int(in_channels)
        self.inc = ConvBlock(in_channels, c1)
        self.down1 = ConvBlock(c1, c2)
        self.down2 = ConvBlock(c2, c3)
        self.down3 = ConvBlock(c3, c4)
        self.up3 = ConvBlock(c4 + c3, c3)
        self.up2 = ConvBlock(c3 + c2, c2)
        self.up1 = ConvBlock(c2 + c1, c1)
        self.outc = nn.Conv2d(c1, out_channels, kernel_size=1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.1, mode="fan_in", nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"ConcentrationNet: expected (N, {self.in_channels}, H, W), got "
                             f"{tuple(x.shape)}")
        if x.shape[-1] % 8 or x.shape[-2] % 8:
            raise ValueError("ConcentrationNet: H and W must be multiples of 8, got "
                             f"{tuple(x.shape[-2:])}")
        x1 = self.inc(x)
        x2 = self.down1(F.avg_pool2d(x1, 2))
        x3 = self.down2(F.avg_pool2d(x2, 2))
        x4 = self.down3(F.avg_pool2d(x3, 2))
        up = lambda t: F.interpolate(t, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        y = self.up3(torch.cat([up(x4), x3], dim=1))
        y = self.up2(torch.cat([up(y), x2], dim=1))
        y = self.up1(torch.cat([up(y), x1], dim=1))
        return self.outc(y)


def concentration_param_count(in_channels: int = 10, base: int = 16, out_channels: int = 3) -> int:
    """Hand count of ConcentrationNet's parameters (3x3 convs without bias + BN scale/shift)."""

    def block(cin, cout):
        return 9 * cin * cout + 2 * 9 * cout * cout + 3 * 2 * cout

    c1, c2, c3, c4 = base, 2 * base, 4 * base, 8 * base
    return (
        block(in_channels, c1) + block(c1, c2) + block(c2, c3) + block(c3, c4)
        + block(c4 + c3, c3) + block(c3 + c2, c2) + block(c2 + c1, c1)
        + c1 * out_channels + out_channels
    )
