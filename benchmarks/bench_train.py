"""Training throughput: SonoNet-16 updates/s, interaction steps/s, projected paper wall time, memory.

``python -m benchmarks.bench_train [--quick]`` prints the figures as JSON. Figures:

* ``train_updates_per_s_150_b32``: DQN training steps per second (SonoNet-16, 150 x 150,
  4 frames, batch 32: online forward + backward + Adam step + target forward), median,
  with torch's default threads (``_1thread``: one thread; on a shared machine the
  multi-threaded figure drops sharply whenever another process takes a core);
  ``train_update_gflops_150_b32`` the arithmetic per step, ``train_update_gflop_per_s`` the
  rate reached and ``train_fraction_of_matmul_peak`` that rate over a large fp32 matmul's
  (this machine's practical peak);
* the same at the quick preset's 64 x 64, width 0.5, with the networks in NCHW and in
  NHWC (``channels_last``, what ``train.dqn`` uses) interleaved, and their ratio;
* ``train_interaction_steps_per_s_150``: the RL loop without updates (epsilon-greedy
  action from the network, one ``ProbeNav-v0`` step with ``robot="none"`` on the analytic
  phantom, replay insert); ``train_expert_steps_per_s_150``: demonstration collection;
* ``train_paper_projected_hours_intra`` / ``_inter``: demonstrations (100k steps) +
  pre-training (10k updates) + 160k / 200k training steps and 10x as many interaction
  steps, from the rates above (one environment, this machine);
* ``train_replay_100k_150_gb``: replay memory arrays at the paper's capacity;
  ``train_replay_100k_rss_gb`` the resident memory it added once filled (full run only)
  and ``train_peak_rss_gb`` the process peak.
"""

from __future__ import annotations

import json
import resource
import sys
import time

import numpy as np


def _rss_gb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 1e9


def _conv_gflops(net, shape: tuple[int, int], in_ch: int = 4) -> float:
    """Multiply-adds x 2 of one forward pass of one image, in GFLOP."""
    import torch

    total = [0]

    def hook(mod, inp, out):
        k = mod.kernel_size[0] * mod.kernel_size[1]
        total[0] += 2 * mod.in_channels * mod.out_channels * k * out.shape[2] * out.shape[3]

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        net.eval()(torch.zeros(1, in_ch, *shape))
    for h in handles:
        h.remove()
    return total[0] / 1e9


def _update_rate(shape: tuple[int, int], width: float, repeats: int, batch: int = 32, channels_last: bool = False,
                 **options) -> tuple[float, float]:
    """(updates/s, GFLOP per update) of ``train.dqn.dqn_update`` (replay sampling, online
    forward + backward + Adam step + target forward) on a replay memory of random frames;
    ``options``: other :class:`train.dqn.Config` fields (e.g. ``double=True``)."""
    import torch

    from train.dqn import Config, dqn_update
    from train.replay import ReplayMemory
    from train.sononet import SonoNet16

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    replay = ReplayMemory(2_000, shape, 4, 1, seed=0)
    obs = rng.integers(0, 256, (4, *shape), dtype=np.uint8)
    replay.start_episode(0, obs)
    for t in range(1_500):
        obs = np.concatenate([obs[1:], rng.integers(0, 256, (1, *shape), dtype=np.uint8)])
        replay.add(0, t % 10, float(rng.normal()), t % 100 == 99, obs, t % 10)
    cfg = Config(batch_size=batch, **options)
    net, target = SonoNet16(4, 10, width), SonoNet16(4, 10, width).eval()
    if channels_last:
        net.channels_last(), target.channels_last()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    device = torch.device("cpu")
    step = lambda: float(dqn_update(net, target, opt, replay, cfg, device, 1e-3, 1.0)["loss"])  # noqa: E731
    step()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    fwd = _conv_gflops(SonoNet16(4, 10, width), shape)
    return 1.0 / float(np.median(times)), batch * fwd * 4  # online fwd + bwd (2x) + target fwd


def _matmul_gflop_per_s(n: int = 2048, repeats: int = 5) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / float(np.median(times)) / 1e9


def _interaction_rates(steps: int) -> tuple[float, float]:
    """(epsilon-greedy RL steps/s, expert demonstration steps/s) at 150 x 150, one env."""
    import torch

    from sono_mj.phantom import make_phantom
    from sono_mj.policies import ExpertPolicy
    from train.dqn import GreedyQPolicy, Rollout, epsilon_greedy
    from train.replay import ReplayMemory
    from train.sononet import SonoNet16
    from gymnasium.vector import AutoresetMode, SyncVectorEnv
    import gymnasium as gym

    import sono_mj  # noqa: F401

    volume = make_phantom(voxel_mm=0.5)
    envs = SyncVectorEnv([lambda: gym.make("SonoMJ/ProbeNav-v0", volumes=[volume], robot="none")], autoreset_mode=AutoresetMode.DISABLED)
    replay = ReplayMemory(10_000, (150, 150), 4, 1)
    rollout = Rollout(envs, seed=0, replay=replay)
    policy = GreedyQPolicy(SonoNet16(4, 10), torch.device("cpu"))
    rng = np.random.default_rng(0)
    obs = rollout.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _ = rollout.step(epsilon_greedy(policy, obs, 0.1, rng, 10))
    rl = steps / (time.perf_counter() - t0)
    expert = ExpertPolicy()
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _ = rollout.step(expert(obs, envs))
    demo = steps / (time.perf_counter() - t0)
    envs.close()
    return rl, demo


def run(quick: bool = False) -> dict:
    import torch

    from train.replay import ReplayMemory

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    ups150_1t, _ = _update_rate((150, 150), 1.0, 2 if quick else 5)
    torch.set_num_threads(threads)
    ups150, gflop150 = _update_rate((150, 150), 1.0, 3 if quick else 10)
    # NCHW and NHWC interleaved, so that both see the same machine load
    ups64, ups64_cl = [], []
    for _ in range(2 if quick else 4):
        ups64.append(_update_rate((64, 64), 0.5, 3 if quick else 5)[0])
        ups64_cl.append(_update_rate((64, 64), 0.5, 3 if quick else 5, channels_last=True)[0])
    ups64, ups64_cl = float(np.median(ups64)), float(np.median(ups64_cl))
    peak = _matmul_gflop_per_s()
    rl_sps, demo_sps = _interaction_rates(30 if quick else 200)
    figures: dict = {
        "train_torch_threads": threads,
        "train_updates_per_s_150_b32": ups150,
        "train_updates_per_s_150_b32_1thread": ups150_1t,
        "train_update_gflops_150_b32": gflop150,
        "train_update_gflop_per_s": ups150 * gflop150,
        "train_matmul_gflop_per_s": peak,
        "train_fraction_of_matmul_peak": ups150 * gflop150 / peak,
        "train_updates_per_s_64_b32_width05": ups64,
        "train_updates_per_s_64_b32_width05_channels_last": ups64_cl,
        "train_channels_last_speedup_64": ups64_cl / ups64,
        "train_interaction_steps_per_s_150": rl_sps,
        "train_expert_steps_per_s_150": demo_sps,
    }
    for setting, iterations in (("intra", 160_000), ("inter", 200_000)):
        seconds = 100_000 / demo_sps + 10_000 / ups150 + iterations / ups150 + 10 * iterations / rl_sps
        figures[f"train_paper_projected_hours_{setting}"] = seconds / 3600
    mem = ReplayMemory(100_000, (150, 150), 4, 1)
    figures["train_replay_100k_150_gb"] = mem.nbytes / 1e9
    if not quick:  # touch every page: the resident memory the full memory takes
        before = _rss_gb()
        mem.frames.fill(1)
        figures["train_replay_100k_rss_gb"] = _rss_gb() - before
    del mem
    figures["train_peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return figures


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
