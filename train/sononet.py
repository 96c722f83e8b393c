"""SonoNet-16 (Baumgartner et al., IEEE TMI 2017) as SonoRL's Q-network.

Written from the published description: thirteen 3x3 convolutions (no bias) + batch norm +
ReLU in the VGG-like pattern ``16, 16, M, 32, 32, M, 64, 64, 64, M, 128, 128, 128, M, 128,
128, 128`` (``M`` = 2x2 max-pool), then the adaptation layers: 1x1 convolution to half the
feature channels, batch norm, ReLU, 1x1 convolution to the number of outputs, batch norm and
global average pooling. SonoRL drops the final softmax, so the outputs are Q-values.

With 4 stacked input frames and 10 actions it has 930,964 parameters (~0.93 M). ``width``
scales every channel count (``width=0.5`` gives 8..64 channels, about a quarter of the
parameters), used by the reduced presets.

Two options that are off in the published network: ``dueling=True`` gives the last 1x1
convolution one more output channel, the state value ``V``, and returns
``Q = V + A - mean_a A`` (Wang et al., 2016); ``head_norm=False`` drops the batch norm on
the outputs, whose training-mode batch statistics standardise each action's Q-values
over the minibatch (so the Q-values trained and the Q-values acted on, with running
statistics, differ).

``aux_outputs=K`` adds an auxiliary head, a linear map from the globally pooled features
to ``K`` numbers (:meth:`SonoNet16.forward_aux`), trained on privileged targets that only
the simulator knows (the goal's pose in the probe frame, :mod:`train.aux`); the Q-values
never read it, so the agent still acts on images alone.

``coord_conv=True`` appends two constant input channels, each pixel's row and column
scaled to [-1, 1] (CoordConv, Liu et al., NeurIPS 2018). The global average pooling at
the end makes the published network nearly blind to *where* in the image a structure
lies: an in-plane shift of the laminae changes the pooled features only through the
zero padding at the borders, while the in-plane moves (``+y'`` / ``-y'``) are decided by
exactly that offset. With the coordinates in the input, a feature can respond to
"lamina, left of centre" and survive the pooling. It adds ``2 * 3 * 3 * c`` weights to
the first convolution (c = its output channels). Measured on the supervised bound at
64 x 64: no gain (the 4 x 4 last map's receptive fields already cover the whole image,
padding included; docs/training.md).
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
        dueling: bool = False,
        head_norm: bool = True,
        action_code: bool = False,
        aux_outputs: int = 0,
        coord_conv: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels = int(in_channels)
        self.num_outputs = int(num_outputs)
        self.width = float(width)
        self.dueling = bool(dueling)
        self.head_norm = bool(head_norm)
        self.action_code = bool(action_code)
        self.aux_outputs = int(aux_outputs)
        self.coord_conv = bool(coord_conv)
        feats: list[nn.Module] = []
        c_in = self.in_channels + (2 if self.coord_conv else 0)
        for spec in layers:
            if spec == "M":
                feats.append(nn.MaxPool2d(kernel_size=2, stride=2))
                continue
            c_out = _scaled(int(spec), width)
            feats += [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
            c_in = c_out
        self.features = nn.Sequential(*feats)
        c_adapt = max(1, c_in // 2)
        c_out = self.num_outputs + (1 if self.dueling else 0)
        self.adaptation = nn.Sequential(
            nn.Conv2d(c_in, c_adapt, kernel_size=1, bias=False),
            nn.BatchNorm2d(c_adapt),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_adapt, c_out, kernel_size=1, bias=not self.head_norm),
            nn.BatchNorm2d(c_out) if self.head_norm else nn.Identity(),
        )
        self.code_embedding = nn.Linear(self.in_channels * self.num_outputs, c_adapt) if self.action_code else None
        self.aux_head = nn.Linear(c_in, self.aux_outputs) if self.aux_outputs else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def channels_last(self) -> "SonoNet16":
        """Keep weights and activations in NHWC order (about 1.2x faster updates on this
        x86 CPU, ``benchmarks/bench_train.py``); the results are the same up to rounding."""
        self.to(memory_format=torch.channels_last)
        self._channels_last = True
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._q_values(*self._features(x))

    def forward_aux(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Q-values, auxiliary outputs)`` from one pass through the features."""
        if self.aux_head is None:
            raise ValueError("forward_aux needs a network built with aux_outputs > 0")
        features, code = self._features(x)
        return self._q_values(features, code), self.aux_head(features.mean(dim=(2, 3)))

    def _features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        code = None
        if self.action_code:
            code = x[:, :, 0, : self.num_outputs].reshape(x.shape[0], -1)
            code = code.float().div_(255.0) if code.dtype == torch.uint8 else code.float()
            x = x[:, :, 1:, :]
        if getattr(self, "_channels_last", False):
            x = x.contiguous(memory_format=torch.channels_last)
        if x.dtype == torch.uint8:
            x = x.float().div_(255.0)
        if self.coord_conv:
            x = torch.cat([x, _coordinate_planes(x)], dim=1)
        return self.features(x), code

    def _q_values(self, x: torch.Tensor, code: torch.Tensor | None) -> torch.Tensor:
        if code is None:
            x = self.adaptation(x)
        else:
            conv, norm, relu, *rest = self.adaptation
            x = relu(norm(conv(x)) + self.code_embedding(code)[:, :, None, None])
            for layer in rest:
                x = layer(x)
        x = x.mean(dim=(2, 3))  # global average pooling (no softmax)
        if not self.dueling:
            return x
        value, advantage = x[:, :1], x[:, 1:]
        return value + advantage - advantage.mean(dim=1, keepdim=True)

    def config(self) -> dict:
        """Constructor arguments (stored next to the weights in checkpoints)."""
        cfg = {"in_channels": self.in_channels, "num_outputs": self.num_outputs, "width": self.width}
        if self.dueling:
            cfg["dueling"] = True
        if not self.head_norm:
            cfg["head_norm"] = False
        if self.action_code:
            cfg["action_code"] = True
        if self.aux_outputs:
            cfg["aux_outputs"] = self.aux_outputs
        if self.coord_conv:
            cfg["coord_conv"] = True
        return cfg


def _coordinate_planes(x: torch.Tensor) -> torch.Tensor:
    """``(B, 2, H, W)``: row and column of every pixel, linearly from -1 to 1."""
    b, _, h, w = x.shape
    rows = torch.linspace(-1.0, 1.0, h, dtype=x.dtype, device=x.device)[:, None].expand(h, w)
    cols = torch.linspace(-1.0, 1.0, w, dtype=x.dtype, device=x.device)[None, :].expand(h, w)
    return torch.stack([rows, cols])[None].expand(b, 2, h, w)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
