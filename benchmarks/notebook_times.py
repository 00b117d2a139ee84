"""How long each notebook takes to run, with an empty cache (cold) and again with it full (warm).

Usage: ``python benchmarks/notebook_times.py [NN ...]`` (default: every notebook of solutions/).

Each notebook is executed the way ``python -m labkit notebooks --execute`` and ``pytest --nbval``
run it (``labkit.course.coursekit.execute_notebook``), on a copy beside it (`solutions/.timing_NN_*.ipynb`), so the stored
outputs in the repository are not touched. "Cold" gives each notebook its own new, empty notebook
cache (``$LABKIT_NOTEBOOK_CACHE``) and no ``data/notebook03_demos``: a student who opens that
notebook first. "Warm" runs the same copy again on the cache the cold run filled. The size of that
notebook's cache is printed too (what the guide's disk figures come from; the notebooks share most
entries, so the cache of a student who ran all of them is nearer the largest than the sum).
``data/notebook03_demos`` is deleted before each notebook (notebook 03 makes it again). The instructor's guide
(docs/instructors.md) quotes this script's output.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _size_mib(folder: Path) -> float:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) / 2**20 if folder.exists() else 0.0


def main(only: list[str]) -> None:
    from labkit.course import cache, coursekit

    notebooks = sorted(p for p in (REPO / "solutions").glob("*.ipynb") if not only or p.name[:2] in only)
    # ignore_cleanup_errors: on Windows a file a kernel still holds open cannot be deleted (3.10+)
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        print(f"{'notebook':28s} {'cold s':>7s} {'warm s':>7s} {'cache MiB':>10s}", flush=True)
        for path in notebooks:
            folder = Path(tmp) / path.stem
            os.environ[cache.CACHE_ENV] = str(folder)  # the kernels inherit it
            shutil.rmtree(REPO / "data" / "notebook03_demos", ignore_errors=True)
            times = []
            for _ in ("cold", "warm"):
                copy = REPO / "solutions" / f".timing_{path.name}"  # same folder: same relative paths
                shutil.copy(path, copy)
                try:
                    started = time.perf_counter()
                    coursekit.execute_notebook(copy)
                    times.append(time.perf_counter() - started)
                finally:
                    copy.unlink(missing_ok=True)
            print(f"{path.stem:28s} {times[0]:7.0f} {times[1]:7.0f} {_size_mib(folder):10.0f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
