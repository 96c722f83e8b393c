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


def test_coord_conv_feeds_each_pixels_row_and_column() -> None:
    """The first convolution sees the frames (scaled to [0, 1]) and two planes: the row
    and the column of every pixel, from -1 to 1."""
    plain, coord = SonoNet16(4, 10, width=0.5), SonoNet16(4, 10, width=0.5, coord_conv=True)
    first = coord.features[0]
    assert first.in_channels == 6
    assert count_parameters(coord) - count_parameters(plain) == 2 * 3 * 3 * first.out_channels
    seen = {}
    first.register_forward_hook(lambda m, inputs, out: seen.update(x=inputs[0].detach()))
    frames = torch.randint(0, 256, (2, 4, 17, 33), dtype=torch.uint8)
    coord.eval()(frames)
    x = seen["x"]
    assert torch.allclose(x[:, :4], frames.float() / 255.0)
    assert torch.allclose(x[0, 4, :, 3], torch.arange(17) / 8.0 - 1.0)  # rows
    assert torch.allclose(x[1, 5, 2, :], torch.arange(33) / 16.0 - 1.0)  # columns
    assert SonoNet16(**coord.config()).coord_conv


def _bar_images(columns: torch.Tensor) -> torch.Tensor:
    """16 x 16 images, black but for a vertical bar (rows 4-11) at the given column."""
    images = torch.zeros(len(columns), 1, 16, 16)
    images[torch.arange(len(columns)), 0, 4:12, columns] = 1.0
    return images


def test_coord_conv_tells_where_a_structure_lies_that_pooling_hides() -> None:
    """Left or right of centre: away from the borders, a shifted bar gives the plain
    network's globally pooled outputs exactly the same values, so it cannot learn the
    side; with the coordinate planes it can."""
    torch.manual_seed(0)
    layers = (4, 4)  # two 3x3 convolutions: the bar at columns 4-11 never reaches the padding
    columns = torch.randint(4, 12, (512,))
    images, labels = _bar_images(columns), (columns >= 8).long()
    nets = {name: SonoNet16(1, 2, width=1.0, layers=layers, coord_conv=name == "coord") for name in ("plain", "coord")}
    out = nets["plain"].eval()(_bar_images(torch.tensor([4, 11])))
    assert torch.allclose(out[0], out[1], atol=1e-6)
    accuracy = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions: more threads only contend
    try:
        for name, net in nets.items():
            net.train()
            opt = torch.optim.Adam(net.parameters(), lr=1e-2)
            for _ in range(80):
                idx = torch.randint(0, len(images), (32,))
                loss = torch.nn.functional.cross_entropy(net(images[idx]), labels[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                accuracy[name] = (net.eval()(images).argmax(1) == labels).float().mean().item()
    finally:
        torch.set_num_threads(threads)
    assert accuracy["coord"] >= 0.95, accuracy
    assert accuracy["plain"] <= 0.6, accuracy
