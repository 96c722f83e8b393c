"""Image sampling and robot-free environment throughput, without and with the confidence reward."""

from __future__ import annotations

import json
import time

import numpy as np


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def run(quick: bool = False) -> dict:
    import gymnasium as gym

    import sono_mj  # noqa: F401
    from sono_mj.imaging import ConvexProbe, LinearProbe, sample_image
    from sono_mj.phantom import make_phantom
    from sono_mj.pose import ProbePose

    volume = make_phantom(voxel_mm=0.5)
    rng = np.random.default_rng(0)
    centre = (volume.lower + volume.upper) / 2
    poses = [ProbePose.upright(centre + [rng.uniform(-0.01, 0.01), rng.uniform(-0.02, 0.02), 0.0], rng.uniform(0, 6.3)) for _ in range(16)]
    repeats = 20 if quick else 200
    linear, convex = LinearProbe(), ConvexProbe()
    i = iter(range(10**9))
    figures = {
        "sample_linear_150_ms": _median_ms(lambda: sample_image(volume, poses[next(i) % 16], linear), repeats),
        "sample_convex_150_ms": _median_ms(lambda: sample_image(volume, poses[next(i) % 16], convex), repeats),
    }
    env = gym.make("SonoMJ/ProbeNav-v0", volumes=[volume], robot="none")
    env.reset(seed=0)
    env.action_space.seed(0)
    steps = 200 if quick else 2000

    def one_step():
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()

    step_ms = _median_ms(one_step, steps)
    figures["env_step_none_ms"] = step_ms
    figures["env_steps_per_s_none"] = 1e3 / step_ms
    env.close()
    # The same with the confidence-aware reward: one 150 x 150 confidence map per step.
    env = gym.make("SonoMJ/ProbeNav-v0", volumes=[volume], robot="none", confidence=True)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(3):  # compile and set up the confidence solver outside the timing
        one_step()
    step_ms = _median_ms(one_step, steps // 4)
    figures["env_step_none_confidence_ms"] = step_ms
    figures["env_steps_per_s_none_confidence"] = 1e3 / step_ms
    env.close()
    return figures


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
