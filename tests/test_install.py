"""Issue 22: ``pip install -e .`` alone (no requirements.txt) gives a working labkit, the way Colab's
first cell installs it: in a new venv that sees the packages of the Python running the tests (as
Colab's preinstalled torch, numpy, matplotlib and transformers, whether that Python is a venv's or
the system's), pip installs labkit, keeps the torch it finds (it satisfies
pyproject's lower bound), and ``python -m labkit rollout`` runs an episode and writes its film strip.

The venv gets a copy of the project (pyproject.toml, README.md, labkit/), so building it writes
nothing into this working tree, and its editable install points at the copy; the system's own
install of labkit is left as it is (pip does not uninstall outside a venv).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VERSION = "import torch, labkit; print(torch.__version__); print(labkit.__file__)"


def _run(command: list, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(part) for part in command], capture_output=True, text=True, **kwargs)


def _tail(result: subprocess.CompletedProcess, lines: int = 30) -> str:
    return "\n".join((result.stdout + result.stderr).splitlines()[-lines:])


def _can_fetch_build_requirements(python: Path) -> str | None:
    """Why pip could not fetch setuptools for the isolated build, or None when it can."""
    result = _run([python, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:", "setuptools>=64",
                   "-d", python.parent.parent / "probe", "-q"], timeout=120)
    return None if result.returncode == 0 else _tail(result, 5)


def _see_these_packages(python: Path) -> None:
    """Let the new venv's ``python`` import the running interpreter's packages, after its own.

    ``venv --system-site-packages`` would show it the *base* interpreter's packages only: run from a
    venv (as the README's set-up is), the tests' torch would not be there. A ``.pth`` file of the
    running interpreter's site-packages folders works from a venv and from the system alike.
    """
    own = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], timeout=60).stdout.strip()
    outer = [path for path in sys.path if path.endswith("site-packages") and Path(path).is_dir()]
    outer = outer or [sysconfig.get_paths()["purelib"]]
    (Path(own) / "_tests_outer_packages.pth").write_text("\n".join(outer) + "\n")


def test_pip_install_e_alone_keeps_the_preinstalled_torch_and_runs_a_rollout(tmp_path):
    project = tmp_path / "labkit-src"
    project.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, project / name)
    shutil.copytree(REPO / "labkit", project / "labkit", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))

    venv = tmp_path / "venv"
    created = _run([sys.executable, "-m", "venv", venv], timeout=120)
    assert created.returncode == 0, _tail(created)
    python = venv / "bin" / "python"
    _see_these_packages(python)
    before = _run([python, "-c", "import torch; print(torch.__version__)"], timeout=120)
    assert before.returncode == 0, _tail(before)
    torch_before = before.stdout.strip()
    why = _can_fetch_build_requirements(python)
    if why is not None:
        pytest.skip(f"pip cannot fetch setuptools to build labkit (no network?):\n{why}")

    install = _run([python, "-m", "pip", "install", "-e", project], cwd=tmp_path, timeout=600)
    assert install.returncode == 0, _tail(install)
    installed = [line for line in install.stdout.splitlines() if line.startswith("Successfully installed")]
    assert installed and "torch-" not in installed[0], installed

    after = _run([python, "-c", VERSION], cwd=tmp_path, timeout=120)
    assert after.returncode == 0, _tail(after)
    torch_after, labkit_file = after.stdout.strip().splitlines()[-2:]
    assert torch_after == torch_before, (torch_before, torch_after)
    assert Path(labkit_file).resolve().is_relative_to(project.resolve()), labkit_file

    film = tmp_path / "film.png"
    rollout = _run([python, "-m", "labkit", "rollout", "--instruction", "put the cyan star into the pink pan",
                    "--save", film], cwd=tmp_path, timeout=300)
    assert rollout.returncode == 0, _tail(rollout)
    assert film.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
