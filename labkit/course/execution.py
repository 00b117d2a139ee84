"""Course notebooks run the same way every time: the kernel's environment, execution, and the file written.

Why this exists: ``pytest --nbval`` compares every cell's stored output with a fresh run, so the
stored outputs must come from a run under the same conditions as the test: the same kernel, the
notebook's folder as working directory and the same environment (:func:`notebook_env`, which
``conftest.py`` applies too). :func:`execute_notebook` records outputs that way; the Gradescope
autograder runs its kernels in :func:`notebook_env` as well.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping
from pathlib import Path

import nbformat
from nbformat import NotebookNode

from labkit.atomic import write_text

__all__ = [
    "NOTEBOOK_ENV",
    "NOTEBOOK_ENV_UNSET",
    "THREADS_ENV",
    "THREAD_VARIABLES",
    "MAX_NOTEBOOK_THREADS",
    "PACKAGE_ROOT",
    "notebook_threads",
    "apply_notebook_env",
    "notebook_env",
    "execute_notebook",
    "relative_paths",
    "write_notebook",
]

# Pinned for every notebook kernel: by execute_notebook (recording) and by conftest.py (testing).
# Two threads keep float results and timings independent of the machine's core count;
# a fixed hash seed keeps set/dict iteration order of strings stable between runs.
NOTEBOOK_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "2",
    "MKL_NUM_THREADS": "2",
    "OPENBLAS_NUM_THREADS": "2",
    "PYTHONHASHSEED": "0",
    # debugpy otherwise warns about frozen modules on stderr at kernel start.
    "PYDEVD_DISABLE_FILE_VALIDATION": "1",
}
# Removed, so that ipykernel picks its inline backend and figures are stored as images.
# LABKIT_NOTEBOOK_SCALE (how big the notebooks' runs are) is passed through untouched.
NOTEBOOK_ENV_UNSET: tuple[str, ...] = ("MPLBACKEND",)


#: Overrides the kernels' thread count (``NOTEBOOK_ENV``'s two), for two runs side by side on two
#: cores: ``LABKIT_NOTEBOOK_THREADS=1`` each, so that neither run's OpenMP team waits at every
#: operation for a thread the other run holds the core of (``.ci/run`` does so). Training results
#: are not bit-for-bit the same at another thread count; the notebooks assert their substance.
THREADS_ENV = "LABKIT_NOTEBOOK_THREADS"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
MAX_NOTEBOOK_THREADS = 256


def notebook_threads(environ: Mapping[str, str]) -> str:
    """The kernels' thread count: ``$LABKIT_NOTEBOOK_THREADS`` when set, else :data:`NOTEBOOK_ENV`'s.

    Raises:
        ValueError: the variable is set to anything but a whole number from 1 to 256.
    """
    asked = environ.get(THREADS_ENV, "").strip()
    if not asked:
        return NOTEBOOK_ENV["OMP_NUM_THREADS"]
    if not asked.isdigit() or not 1 <= int(asked) <= MAX_NOTEBOOK_THREADS:
        raise ValueError(f"{THREADS_ENV}={asked!r} is not a thread count;"
                         f" valid: a whole number from 1 to {MAX_NOTEBOOK_THREADS} (unset: 2)")
    return str(int(asked))


def apply_notebook_env(environ: MutableMapping[str, str]) -> None:
    """Pin :data:`NOTEBOOK_ENV` and drop :data:`NOTEBOOK_ENV_UNSET` in ``environ``, in place.

    The thread counts follow ``$LABKIT_NOTEBOOK_THREADS`` where it is set (:func:`notebook_threads`).
    """
    threads = notebook_threads(environ)
    for name in NOTEBOOK_ENV_UNSET:
        environ.pop(name, None)
    environ.update(NOTEBOOK_ENV)
    environ.update({name: threads for name in THREAD_VARIABLES})


def notebook_env() -> dict[str, str]:
    """The environment notebook kernels run in: this process's, with the course's pins applied."""
    env = dict(os.environ)
    apply_notebook_env(env)
    return env


def execute_notebook(path: str | Path, timeout_s: int = 600) -> None:
    """Run the notebook at ``path`` top to bottom and store its outputs in place.

    Runs like ``pytest --nbval`` will: kernel ``python3``, the notebook's folder as working
    directory, :func:`notebook_env`. Execution counts are kept (nbval skips cells without one);
    per-cell timestamps are dropped, and so is the widgets' state (notebook metadata
    ``"widgets"``): a replay's state holds every frame as a PNG (about 100 KB in notebook 06),
    would change on every run, and nbval never reads it; each widget's output keeps its film
    strip and summary (:mod:`labkit.widgets`). The file is replaced atomically, and left as it was
    when a cell fails (``nbclient.exceptions.CellExecutionError``) or times out.
    """
    from nbclient import NotebookClient  # imported here: only this function needs a kernel

    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=timeout_s,
        kernel_name="python3",
        record_timing=False,
        store_widget_state=False,
        resources={"metadata": {"path": str(path.parent.resolve())}},
    )
    client.execute(env=notebook_env())
    nb.metadata.pop("widgets", None)  # also a state saved by Jupyter before
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        for output in cell.get("outputs", []):
            if output.get("output_type") == "error":
                output["traceback"] = [relative_paths(line) for line in output["traceback"]]
    write_notebook(nb, path)


#: The folder that holds the ``labkit`` package (the repository root of a checkout).
PACKAGE_ROOT = Path(__file__).resolve().parents[2]


def relative_paths(text: str, root: Path = PACKAGE_ROOT) -> str:
    """``text`` with this machine's checkout path removed (``/home/me/labkit/labkit/x.py`` → ``labkit/x.py``).

    Stored tracebacks then read the same on every machine and leak no one's home folder.
    """
    return text.replace(f"{root}{os.sep}", "")


def write_notebook(nb: NotebookNode, path: Path) -> None:
    """Write ``nb`` to ``path`` so that a reader never sees a half-written file."""
    text = nbformat.writes(nb)
    write_text(path, text if text.endswith("\n") else text + "\n")
