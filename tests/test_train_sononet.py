"""SonoNet-16 Q-network: published size, shapes, input handling."""

from __future__ import annotations

import torch

from train.sononet import SonoNet16, count_parameters


def test_published_parameter_count() -> None:
    assert count_parameters(SonoNet16(4, 10)) == 930_964  # ~0.93 M
    assert count_parameters(SonoNet16(4, 10, width=0.5)) == 233_620


def test_q_values_shape_and_uint8_scaling() -> None:
    torch.manual_seed(0)
    net = SonoNet16(4, 10, width=0.25).eval()
    x = torch.randint(0, 256, (3, 4, 32, 32), dtype=torch.uint8)
    q = net(x)
    assert q.shape == (3, 10)
    torch.testing.assert_close(q, net(x.float() / 255.0))
    assert SonoNet16(4, 10).eval()(torch.zeros(1, 4, 150, 150, dtype=torch.uint8)).shape == (1, 10)
