"""SonoNet-16 (Baumgartner et al., IEEE TMI 2017) as SonoRL's Q-network.

Written from the published description: thirteen 3x3 convolutions (no bias) + batch norm +
ReLU in the VGG-like pattern ``16, 16, M, 32, 32, M, 64, 64, 64, M, 128, 128, 128, M, 128,
128, 128`` (``M`` = 2x2 max-pool), then the adaptation layers: 1x1 convolution to half the
feature channels, batch norm, ReLU, 1x1 convolution to the number of outputs, batch norm and
global average pooling. SonoRL drops the final softmax, so the outputs are Q-values.

With 4 stacked input frames and 10 actions it has 930,964 parameters (~0.93 M). ``width``
scales every channel count (``width=0.5`` gives 8..64 channels, about a quarter of the
parameters), used by the reduced presets.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

#: Feature-layer pattern of SonoNet-16: channel counts, "M" = 2x2 max-pool.
SONONET16_LAYERS: tuple[int | str, ...] = (16, 16, "M", 32, 32, "M", 64, 64, 64, "M", 128, 128, 128, "M", 128, 128, 128)


def _scaled(channels: int, width: float) -> int:
    return max(1, int(round(channels * width)))


class SonoNet16(nn.Module):
    """SonoNet-16 without the softmax: ``(B, in_channels, H, W) -> (B, num_outputs)``.

    Args:
        in_channels: stacked frames (4 in the paper).
        num_outputs: actions (10 in the paper).
        width: channel multiplier (1.0 = the published network).
        layers: the feature pattern (default :data:`SONONET16_LAYERS`).

    ``forward`` accepts uint8 images (scaled to [0, 1]) or floats (used as given).
    """

    def __init__(
        self,
        in_channels: int = 4,
        num_outputs: int = 10,
        width: float = 1.0,
        layers: Sequence[int | str] = SONONET16_LAYERS,
    ) -> None:
        super().__init__()
        self.in_channels = int(in_channels)
        self.num_outputs = int(num_outputs)
        self.width = float(width)
        feats: list[nn.Module] = []
        c_in = self.in_channels
        for spec in layers:
            if spec == "M":
                feats.append(nn.MaxPool2d(kernel_size=2, stride=2))
                continue
            c_out = _scaled(int(spec), width)
            feats += [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
            c_in = c_out
        self.features = nn.Sequential(*feats)
        c_adapt = max(1, c_in // 2)
        self.adaptation = nn.Sequential(
            nn.Conv2d(c_in, c_adapt, kernel_size=1, bias=False),
            nn.BatchNorm2d(c_adapt),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_adapt, self.num_outputs, kernel_size=1, bias=False),
            nn.BatchNorm2d(self.num_outputs),
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.uint8:
            x = x.float().div_(255.0)
        x = self.adaptation(self.features(x))
        return x.mean(dim=(2, 3))  # global average pooling -> Q-values (no softmax)

    def config(self) -> dict:
        """Constructor arguments (stored next to the weights in checkpoints)."""
        return {"in_channels": self.in_channels, "num_outputs": self.num_outputs, "width": self.width}


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
