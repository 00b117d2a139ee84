"""Speed figures, measured and printed, never asserted in a timed unit test.

``python -m labkit bench env`` times reset, step and render at a given image
size and the whole oracle episode (reset + 4 actions + 5 observations of both
views), on one core. This machine is shared and noisy: read the medians.
"""

from __future__ import annotations

import statistics
import time

from labkit.env import PutInEnv
from labkit.oracle import Oracle


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def bench_env(episodes: int = 20, image_size: tuple[int, int] = (128, 256), n_distractors: int = 1) -> dict[str, float]:
    """Median seconds of each part of an oracle episode, over ``episodes`` seeded episodes."""
    env = PutInEnv(n_distractors=n_distractors, image_size=image_size)
    resets, steps, renders, episode_s = [], [], [], []
    for seed in range(episodes):
        oracle = Oracle(env, seed=seed)
        start = time.perf_counter()
        obs, info = env.reset(seed=seed)
        resets.append(time.perf_counter() - start)
        done = False
        while not done:
            action = oracle.act(obs, info)
            t = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            steps.append(time.perf_counter() - t)
            done = terminated or truncated or info["actions"] >= 4
        episode_s.append(time.perf_counter() - start)
        for view in ("top", "front"):
            t = time.perf_counter()
            env.render_view(view)
            renders.append(time.perf_counter() - t)
    env.close()
    return {
        "reset_ms": _median_ms(resets),
        "step_ms": _median_ms(steps),
        "render_ms": _median_ms(renders),
        "episode_ms": _median_ms(episode_s),
        "episodes": episodes,
    }


def print_env_bench(result: dict[str, float], image_size: tuple[int, int]) -> None:
    """The figures, one per line, with rates."""
    h, w = image_size
    print(f"env benchmark at {h}x{w}, {result['episodes']} oracle episodes, one core (medians)")
    print(f"reset   {result['reset_ms']:7.1f} ms   ({1000 / result['reset_ms']:6.1f} /s)")
    print(f"step    {result['step_ms']:7.1f} ms   ({1000 / result['step_ms']:6.1f} /s)  one move, incl. both views")
    print(f"render  {result['render_ms']:7.1f} ms   ({1000 / result['render_ms']:6.1f} /s)  one view, RGB + mask")
    print(f"episode {result['episode_ms']:7.1f} ms   (target <= 500 ms): reset + 4 actions + 5 observations")
