"""Speed figures, measured and printed, never asserted in a timed unit test.

``python -m labkit bench env`` times reset, step and render at a given image
size and the whole oracle episode (reset + 4 actions + 5 observations of both
views), on one core. This machine is shared and noisy: read the medians.
"""

from __future__ import annotations

import statistics
import time

from labkit.env import DEFAULT_IMAGE_SIZE_PX, PutInEnv
from labkit.oracle import Oracle
from labkit.tasks import Task, resolve_task


#: The distributions that provide the ``pybullet`` module: the official build, and the fork with
#: wheels for macOS, Windows and Python 3.12+ (requirements.txt picks one per platform).
PYBULLET_DISTRIBUTIONS = ("pybullet", "pybullet-arm64")


def pybullet_build() -> tuple[str, str]:
    """``(distribution, version)`` of the pybullet build in use, e.g. ``("pybullet-arm64", "3.2.8")``.

    The distribution whose installed files hold the imported ``pybullet`` module; where no record
    names that file (a build outside pip), the first of :data:`PYBULLET_DISTRIBUTIONS` installed,
    or ``("unknown", "")`` if none is.
    """
    import importlib.metadata as metadata
    from pathlib import Path

    import pybullet

    module = Path(pybullet.__file__).resolve()
    names = list(dict.fromkeys([*metadata.packages_distributions().get("pybullet", []), *PYBULLET_DISTRIBUTIONS]))
    installed = []
    for name in names:
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        installed.append((dist.metadata["Name"], dist.version))
        if any(Path(dist.locate_file(f)).resolve() == module for f in dist.files or ()):
            return installed[-1]
    return installed[0] if installed else ("unknown", "")


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def bench_env(episodes: int = 20, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
              task: Task | None = None) -> dict[str, float]:
    """Median seconds of each part of an oracle episode, over ``episodes`` seeded episodes of ``task`` (default: Task)."""
    env = PutInEnv(task=resolve_task(task), image_size=image_size)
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
        "pybullet": " ".join(pybullet_build()),
    }


def print_env_bench(result: dict[str, float], image_size: tuple[int, int]) -> None:
    """The figures, one per line, with rates."""
    h, w = image_size
    print(f"env benchmark at {h}x{w}, {result['episodes']} oracle episodes, one core (medians)")
    print(f"reset   {result['reset_ms']:7.1f} ms   ({1000 / result['reset_ms']:6.1f} /s)")
    print(f"step    {result['step_ms']:7.1f} ms   ({1000 / result['step_ms']:6.1f} /s)  one move, incl. both views")
    print(f"render  {result['render_ms']:7.1f} ms   ({1000 / result['render_ms']:6.1f} /s)  one view, RGB + mask")
    build = f", with {result['pybullet']}" if result.get("pybullet") else ""
    print(f"episode {result['episode_ms']:7.1f} ms   (target <= 500 ms): reset + 4 actions + 5 observations{build}")


def bench_demos(n: int = 40, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX, task: Task | None = None,
                workers: tuple[int, ...] = (1, 2)) -> dict[int, dict[str, float]]:
    """Collect ``n`` demos of ``task`` into a temporary folder with each worker count; print demos/s and memory.

    Includes everything a real run pays for (worker start-up, rendering, compression, fsync);
    ``demos/s`` counts kept episodes over the wall time of the whole ``collect_demos`` call.
    """
    import tempfile
    from pathlib import Path

    from labkit.demos import collect  # `bench demos` only: `bench env` and the physics-hash test stay light

    task = resolve_task(task)
    results = {}
    for w in workers:
        with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            summary = collect(Path(tmp) / "demos", n, workers=w, task=task, image_size=image_size)
            size_mib = sum(f.stat().st_size for f in (Path(tmp) / "demos").iterdir()) / 2**20
        results[w] = {"demos_per_s": summary.demos_per_s, "seconds": summary.seconds,
                      "peak_rss_mib": max(summary.worker_peak_rss_mib), "mib_per_demo": size_mib / n}
    h, w_ = image_size
    print(f"demo collection benchmark at {h}x{w_}, {n} demos per run, {task.n_distractors} distractor(s)")
    for w, r in results.items():
        print(f"workers {w}: {r['demos_per_s']:5.2f} demos/s ({r['seconds']:.1f} s; 1000 demos in "
              f"{1000 / r['demos_per_s'] / 60:.1f} min), peak RSS per worker {r['peak_rss_mib']:.0f} MiB, "
              f"{r['mib_per_demo']:.2f} MiB on disk per demo")
    print("workers 1 runs in this process, so its memory includes torch; workers 2 are spawned processes")
    print("target: >= 1.7 demos/s with 2 workers, < 1024 MiB per worker")
    return results


def matmul_gflops(size: int = 2048, dtype: str = "float32", repeats: int = 5) -> float:
    """GFLOP/s of a size² matmul, the fastest of ``repeats``: the CPU's practical peak that training
    is compared with (the fastest, not the median, so that a busy moment cannot lower the peak)."""
    import torch  # torch for `bench train` only: `bench env` and the physics-hash test import bench without it

    dt = getattr(torch, dtype)
    a, b = torch.randn(size, size).to(dt), torch.randn(size, size).to(dt)
    a @ b  # warm up the kernels
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * size**3 / min(times) / 1e9


def _train_step(policy, optimizer, batch, bf16: bool) -> None:
    # torch for `bench train` only: `bench env` and the physics-hash test import bench without it
    import torch

    from labkit.policy import bc_loss

    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        pred = policy(batch)
    loss, _ = bc_loss({k: v.float() for k, v in pred.items()}, batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def _random_batch(config, batch_size: int, shrunk: bool) -> dict:
    """A batch of the shapes training feeds: images already shrunk to the network's size (as
    :meth:`labkit.DemoDataset.batch` gives them) or at the observation size."""
    import torch  # torch for `bench train` only: `bench env` and the physics-hash test import bench without it

    gen = torch.Generator().manual_seed(0)
    b, n = batch_size, config.frames
    h, w = config.image_size if shrunk else config.observation_size
    rgb = torch.randint(0, 256, (b, n, h, w, 3), dtype=torch.uint8, generator=gen)
    batch = {f"rgb_{v}": rgb.float() if shrunk else rgb for v in ("top", "front")}
    batch.update({f"seg_{v}": torch.randint(0, 52, (b, n, h, w), dtype=torch.uint8, generator=gen)
                  for v in ("top", "front")})
    batch.update(ee_state=torch.eye(2)[torch.arange(b) % 2], language=torch.randn(b, config.language_dim, generator=gen),
                 pos=torch.zeros(b, 3), rot=torch.zeros(b, 4), release=torch.zeros(b))
    return batch


def kernels_in_force() -> str:
    """What decides the training kernels here: the CPU's bf16 and AVX-512 flags, ATen's capability,
    the oneDNN/MKL limits set (``ONEDNN_MAX_CPU_ISA=AVX2`` and the like emulate an AVX2 laptop), threads."""
    import os

    import torch  # torch for `bench train` only: `bench env` and the physics-hash test import bench without it

    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as file:  # Linux only
            flags = set(file.read().split())
    except OSError:
        flags = set()
    cpu = ", ".join(f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags) or "unknown"
    limits = ", ".join(f"{k}={os.environ[k]}" for k in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA",
                                                        "MKL_ENABLE_INSTRUCTIONS", "LABKIT_PRECISION") if k in os.environ)
    return (f"CPU flags: {cpu}; ATen capability {torch.backends.cpu.get_cpu_capability()}; "
            f"limits: {limits or 'none'}; {torch.get_num_threads()} threads")


def train_flops_per_sample(config: str = "ours", recipe: str = "fast") -> float:
    """FLOPs of one training sample (forward and backward) of ``config`` under ``recipe``, by torch's own counter."""
    import torch  # torch for `bench train` only: `bench env` and the physics-hash test import bench without it
    from torch.utils.flop_counter import FlopCounterMode

    from labkit.policy import Policy, bc_loss, get_config
    from labkit.training import get_recipe

    recipe = get_recipe(recipe)
    policy = Policy(get_config(config, image_size=recipe.image_size, observation_size=recipe.observation_size))
    batch = _random_batch(policy.config, recipe.batch_size, shrunk=True)
    with FlopCounterMode(display=False) as counter:
        loss, _ = bc_loss({k: v.float() for k, v in policy(batch).items()}, batch)
        loss.backward()
    return counter.get_total_flops() / recipe.batch_size


def train_samples_per_s(config, recipe="notebook", steps: int = 3) -> float:
    """Training samples/s of ``config`` (a name or a PolicyConfig) under ``recipe`` on this machine, now.

    The median of ``steps`` steps after one warm-up step, on random inputs of the shapes training
    feeds, with the recipe's batch, precision, memory format and optimizer: what a notebook's
    training cell says it expects before it starts (a few seconds).
    """
    import torch  # torch for `bench train` only: `bench env` and the physics-hash test import bench without it

    from labkit.policy import Policy
    from labkit.training import MEMORY_FORMAT, _adam_options, _parameter_groups, get_recipe, trained_config, uses_bf16

    recipe = get_recipe(recipe)
    policy = Policy(trained_config(config, recipe, recipe.observation_size)).to(memory_format=MEMORY_FORMAT)
    optimizer = torch.optim.Adam(_parameter_groups(policy, recipe), lr=recipe.lr, **_adam_options(torch.device("cpu")))
    batch = _random_batch(policy.config, recipe.batch_size, shrunk=True)
    bf16 = uses_bf16(recipe, torch.device("cpu"))
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        _train_step(policy, optimizer, batch, bf16)
        times.append(time.perf_counter() - start)
    return recipe.batch_size / statistics.median(times[1:])


def bench_train(config: str = "ours", recipes: tuple[str, ...] = ("paper", "cpu", "fast"), steps: int = 8) -> list[dict]:
    """Training samples/s of ``config`` under each recipe, and the share of the matmul peak it reaches.

    Random inputs of the shapes training feeds (both views, the config's frames, images shrunk
    once to the network's size as :meth:`labkit.DemoDataset.batch` does), the recipe's batch size,
    precision (``$LABKIT_PRECISION`` overrides it), memory format and optimizer (fused Adam with
    the keypoints' own learning rate); the first two steps are warm-up. FLOPs per step come from torch's own counter.
    """
    # torch for `bench train` only: `bench env` and the physics-hash test import bench without it
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from labkit.policy import Policy, get_config
    from labkit.training import MEMORY_FORMAT, _adam_options, _parameter_groups, get_recipe, uses_bf16

    rows = []
    peaks: dict[str, float] = {}  # only the precision trained at: a bf16 matmul takes minutes on a CPU without bf16
    for name in recipes:
        recipe = get_recipe(name)
        cfg = get_config(config, image_size=recipe.image_size, observation_size=recipe.observation_size)
        policy = Policy(cfg).to(memory_format=MEMORY_FORMAT)  # as train keeps it
        optimizer = torch.optim.Adam(_parameter_groups(policy, recipe), lr=recipe.lr,
                                     **_adam_options(torch.device("cpu")))
        batch = _random_batch(cfg, recipe.batch_size, shrunk=True)
        bf16 = uses_bf16(recipe, torch.device("cpu"))
        with FlopCounterMode(display=False) as counter:
            _train_step(policy, optimizer, batch, bf16)
        flops = counter.get_total_flops()
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            _train_step(policy, optimizer, batch, bf16)
            times.append(time.perf_counter() - start)
        median = statistics.median(times[2:])
        dtype = "bfloat16" if bf16 else "float32"
        if dtype not in peaks:
            peaks[dtype] = matmul_gflops(dtype=dtype)
        peak = peaks[dtype]
        rows.append({"recipe": name, "image_size": cfg.image_size, "frames": cfg.frames, "batch": recipe.batch_size,
                     "precision": "bf16 autocast" if bf16 else "fp32", "samples_per_s": recipe.batch_size / median,
                     "gflops": flops / median / 1e9, "peak_gflops": peak, "share_of_peak": flops / median / 1e9 / peak})
    return rows


def print_train_bench(rows: list[dict], config: str) -> None:
    """One line per recipe: samples/s and the achieved share of the matmul peak."""
    print(f"training benchmark, config {config!r} (medians); {kernels_in_force()}")
    for r in rows:
        h, w = r["image_size"]
        print(f"{r['recipe']:>6}: {h}x{w}, {r['frames']} frames, batch {r['batch']}, {r['precision']}: "
              f"{r['samples_per_s']:6.1f} samples/s, {r['gflops']:6.0f} GFLOP/s = "
              f"{100 * r['share_of_peak']:4.1f} % of the {r['peak_gflops']:.0f} GFLOP/s matmul peak")
