"""What each lever does to the notebook recipe's training speed on this CPU, one lever at a time.

Usage: ``python benchmarks/training_levers.py [CONFIG] [--reps N]`` (default ``ours``, 3 repetitions).

Every row is one change against the recipe as ``labkit.training.train`` runs it (the notebook
recipe's network at 32×64, batch 20, both views, channels-last weights, fused Adam, kernels
trimmed to what meets the input (``labkit.policy.TrimmedConv2d``), this machine's threads and
precision): samples/s of a training step on random inputs of the shapes training feeds, the
median of ``--reps`` interleaved repetitions (this machine is shared: rows are measured in turn,
not one after another), and the ratio to the recipe's own row. The first lines say what is in
force: the CPU's bf16 and AVX-512 flags, ATen's capability, oneDNN's and MKL's limits (set
``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2`` to run as an
AVX2 laptop does), the threads, and the matmul peak the share of the peak is taken against.

``torch.compile`` is timed apart: its first step (the compilation) and its steady steps. Success
is not measured here (a step's speed says nothing of it): a lever that changes what is learnt
(batch size) is judged by training it for real; the closing note of the change that added this
script lists both.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from collections.abc import Iterator
from types import SimpleNamespace

import torch
import torch.nn.functional as F

from labkit import bench
from labkit import policy as policy_module
from labkit.embedding import ObjectEmbedding, aligned_input
from labkit.policy import Policy, get_config, shrink
from labkit.stacking import early_fusion
from labkit.training import MEMORY_FORMAT, _adam_options, _parameter_groups, get_recipe, uses_bf16

#: Each lever: its name and the changes it makes to the recipe's step (keywords of _step_rate).
LEVERS = (
    ("the recipe as trained", {}),
    ("kernels not trimmed (plain Conv2d)", {"trim": False}),
    ("contiguous (NCHW) weights", {"memory_format": torch.contiguous_format}),
    ("Adam unfused (foreach)", {"fused": False}),
    ("one thread", {"threads": 1}),
    ("batch 40 (same samples, half the steps)", {"batch": 40}),
    ("input built channels-first (textbook path)", {"undo": "input"}),
    ("nn.Embedding's own lookup", {"undo": "lookup"}),
    ("autograd's slice for trimmed kernels", {"undo": "slice"}),
    ("one-row maps by the convolution", {"undo": "one_row"}),
)
STEPS = 10
WARMUP_STEPS = 3


def _textbook_view(self: Policy, rgb: torch.Tensor, seg: torch.Tensor | None):
    """Policy._view as the notebooks compose it: aligned_input, then early_fusion, channels first."""
    b, n, height, width = rgb.shape[:4]
    size = self.config.image_size
    pixels = shrink(rgb.reshape(b * n, height, width, 3).movedim(-1, 1).float(), size, masks=False)
    masks = shrink(seg.reshape(b * n, 1, height, width), size, masks=True)[:, 0] if self.embedding is not None else None
    image = aligned_input(pixels.movedim(1, -1), masks, self.embedding)
    return early_fusion(image.reshape(b, n, *image.shape[1:])), (masks.reshape(b, n, *size) if masks is not None else None)


def _conv_one_row(x, weight, bias, stride, before, after):
    return F.conv2d(F.pad(x, (before, after)), weight, bias, (1, stride))


#: What each "undo" puts back: the object, the attribute, the implementation the recipe replaced.
UNDO = {
    "input": (Policy, "_view", _textbook_view),
    "lookup": (ObjectEmbedding, "vectors", lambda self, masks: self.table(masks.long())),
    "slice": (policy_module, "_KernelPart", SimpleNamespace(apply=lambda weight, rows, cols: weight[:, :, rows, cols])),
    "one_row": (policy_module, "_one_row", _conv_one_row),
}


@contextlib.contextmanager
def _undone(what: str | None) -> Iterator[None]:
    """The recipe with one of its speed-ups taken out again, for the length of the block."""
    if what is None:
        yield
        return
    owner, name, old = UNDO[what]
    kept = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
    setattr(owner, name, old)
    try:
        yield
    finally:
        setattr(owner, name, kept)


def _policy(config: str, trim: bool, memory_format: torch.memory_format) -> Policy:
    recipe = get_recipe("notebook")
    torch.manual_seed(0)
    policy = Policy(get_config(config, image_size=recipe.image_size, observation_size=recipe.observation_size))
    if not trim:
        for module in policy.modules():
            if type(module) is policy_module.TrimmedConv2d:
                module.__class__ = torch.nn.Conv2d
    return policy.to(memory_format=memory_format)


def _step_rate(config: str, trim: bool = True, memory_format: torch.memory_format = MEMORY_FORMAT,
               fused: bool = True, threads: int | None = None, batch: int | None = None,
               compiled: bool = False, undo: str | None = None) -> tuple[float, float]:
    """(samples/s of the median steady step, seconds of the first step) for one setting."""
    recipe = get_recipe("notebook")
    before = torch.get_num_threads()
    torch.set_num_threads(threads or before)
    try:
        with _undone(undo):
            policy = _policy(config, trim, memory_format)
            options = _adam_options(torch.device("cpu")) if fused else {"foreach": True}
            optimizer = torch.optim.Adam(_parameter_groups(policy, recipe), lr=recipe.lr, **options)
            size = batch or recipe.batch_size
            inputs = bench._random_batch(policy.config, size, shrunk=True)
            bf16 = uses_bf16(recipe, torch.device("cpu"))
            step = bench._train_step
            if compiled:
                model = torch.compile(policy)
                step = lambda _policy, *args: bench._train_step(model, *args)  # noqa: E731
            times = []
            for _ in range(STEPS + WARMUP_STEPS):
                start = time.perf_counter()
                step(policy, optimizer, inputs, bf16)
                times.append(time.perf_counter() - start)
            return size / statistics.median(times[WARMUP_STEPS:]), times[0]
    finally:
        torch.set_num_threads(before)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", default="ours")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (minutes on 2 cores)")
    args = parser.parse_args(argv)
    print(bench.kernels_in_force())
    recipe = get_recipe("notebook")
    peak = bench.matmul_gflops(dtype="bfloat16" if uses_bf16(recipe, torch.device("cpu")) else "float32")
    flops = bench.train_flops_per_sample(args.config, "notebook")
    print(f"config {args.config!r}, notebook recipe: {flops / 1e9:.2f} GFLOP a training sample (torch's counter, "
          f"trimmed kernels); matmul peak {peak:.0f} GFLOP/s")
    rates: dict[str, list[float]] = {name: [] for name, _ in LEVERS}
    for _ in range(args.reps):
        for name, change in LEVERS:
            rates[name].append(_step_rate(args.config, **change)[0])
    base = statistics.median(rates[LEVERS[0][0]])
    for name, _ in LEVERS:
        rate = statistics.median(rates[name])
        print(f"{name:42s} {rate:6.1f} samples/s  x{rate / base:4.2f}   (runs: "
              f"{', '.join(f'{r:.1f}' for r in rates[name])})")
    print(f"the recipe reaches {base * flops / 1e9:.0f} GFLOP/s = {100 * base * flops / 1e9 / peak:.0f} % of the peak; "
          f"{recipe.epochs} epochs of 1200 transitions at that rate: {recipe.epochs * 1200 / base:.0f} s")
    if args.compile:
        rate, first_s = _step_rate(args.config, compiled=True)
        print(f"{'torch.compile (inductor)':42s} {rate:6.1f} samples/s  x{rate / base:4.2f}   "
              f"(its first step, the compilation: {first_s:.0f} s)")


if __name__ == "__main__":
    main()
