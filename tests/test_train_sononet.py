"""SonoNet-16 Q-network: published size, shapes, input handling."""

from __future__ import annotations

import torch

from train.sononet import SonoNet16, count_parameters


def _hand_count(frames: int, actions: int, channels: list[int]) -> int:
    """Parameters of SonoNet-16 counted by hand from the published architecture.

    ``channels``: the 13 convolutions' output channels (the pooling layers hold none).
    Each 3x3 convolution has no bias: ``9 c_in c_out`` weights, then batch norm with a
    scale and a shift per channel: ``2 c_out``. Adaptation: 1x1 convolution to half the
    channels (no bias) + batch norm, 1x1 convolution to the actions (no bias: the batch
    norm after it has the shift) + batch norm.
    """
    total, c_in = 0, frames
    for c_out in channels:
        total += 9 * c_in * c_out + 2 * c_out
        c_in = c_out
    half = c_in // 2
    return total + (c_in * half + 2 * half) + (half * actions + 2 * actions)


def test_published_parameter_count() -> None:
    # 16, 16, M, 32, 32, M, 64, 64, 64, M, 128, 128, 128, M, 128, 128, 128
    published = [16, 16, 32, 32, 64, 64, 64, 128, 128, 128, 128, 128, 128]
    # written out: convolutions 576 + 2304 + 4608 + 9216 + 18432 + 2 * 36864 + 73728 + 5 * 147456
    # = 919,872; their batch norms 2 * (2*16 + 2*32 + 3*64 + 6*128) = 2,112; adaptation
    # 128*64 + 2*64 + 64*10 + 2*10 = 8,980: 930,964 (the ~0.93 M of the paper)
    assert _hand_count(4, 10, published) == 919_872 + 2_112 + 8_980 == 930_964
    assert count_parameters(SonoNet16(4, 10)) == 930_964
    assert count_parameters(SonoNet16(4, 10, width=0.5)) == _hand_count(4, 10, [c // 2 for c in published]) == 233_620
    assert count_parameters(SonoNet16(1, 7, width=0.25)) == _hand_count(1, 7, [c // 4 for c in published])


def test_q_values_shape_and_uint8_scaling() -> None:
    torch.manual_seed(0)
    net = SonoNet16(4, 10, width=0.25).eval()
    x = torch.randint(0, 256, (3, 4, 32, 32), dtype=torch.uint8)
    q = net(x)
    assert q.shape == (3, 10)
    torch.testing.assert_close(q, net(x.float() / 255.0))
    assert SonoNet16(4, 10).eval()(torch.zeros(1, 4, 150, 150, dtype=torch.uint8)).shape == (1, 10)
