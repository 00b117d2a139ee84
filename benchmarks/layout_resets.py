"""Issue 18: every allowed distractor count builds a scene for every seed.

Resets many seeds for each distractor count (0 to MAX_DISTRACTORS) and prints, per count, how many resets
raised (must be 0), how many seeds needed a layout restart, how many fell back to the grid, and the median
reset time. Takes about half an hour on one core at the default seed count:

    python benchmarks/layout_resets.py [seeds per count]
"""

from __future__ import annotations

import statistics
import sys
import time

from labkit.env import LAYOUT_RESTART_BUDGET, MAX_DISTRACTORS, PutInEnv

DEFAULT_SEED_COUNT = 10_000
#: Small images: the benchmark is about layouts, rendering only has to happen.
IMAGE_SIZE_PX = (32, 64)
MS_PER_S = 1000.0


def bench_count(n_distractors: int, seed_count: int) -> dict[str, float]:
    """Reset seeds 0..seed_count-1 with ``n_distractors``; failures, restarts and the median reset time."""
    env = PutInEnv(n_distractors=n_distractors, image_size=IMAGE_SIZE_PX)
    failures, restarted, on_grid, most_restarts, times_s = [], 0, 0, 0, []
    for seed in range(seed_count):
        start_s = time.perf_counter()
        try:
            env.reset(seed=seed)
        except Exception as error:  # noqa: BLE001 - a benchmark counts every failure
            failures.append((seed, repr(error)))
            continue
        times_s.append(time.perf_counter() - start_s)
        restarted += env.layout_restarts > 0
        on_grid += env.layout_restarts > LAYOUT_RESTART_BUDGET
        most_restarts = max(most_restarts, env.layout_restarts)
    env.close()
    for seed, error in failures[:10]:
        print(f"  n_distractors={n_distractors} seed={seed}: {error}")
    return {"failures": len(failures), "restarted": restarted, "grid": on_grid, "most_restarts": most_restarts,
            "median_ms": statistics.median(times_s) * MS_PER_S if times_s else float("nan")}


def main(seed_count: int = DEFAULT_SEED_COUNT) -> int:
    """Print one line per distractor count; the exit status is 1 if any reset raised."""
    print(f"{seed_count} seeds per distractor count, image size {IMAGE_SIZE_PX}, "
          f"restart budget {LAYOUT_RESTART_BUDGET}", flush=True)
    total_failures = 0
    for n in range(MAX_DISTRACTORS + 1):
        started_s = time.perf_counter()
        r = bench_count(n, seed_count)
        total_failures += r["failures"]
        print(f"n_distractors={n}: failures {r['failures']}, seeds that needed a restart {r['restarted']} "
              f"(most restarts {r['most_restarts']}), grid fallbacks {r['grid']}, "
              f"median reset {r['median_ms']:.1f} ms, total {time.perf_counter() - started_s:.0f} s", flush=True)
    print(f"all counts: {total_failures} failures")
    return 1 if total_failures else 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_SEED_COUNT))
