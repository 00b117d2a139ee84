"""Issue 22, every student's machine: requirements.txt installs from wheels alone (no compiler) on
Linux x86_64, macOS 14+ on Apple Silicon and Windows x86_64, on each of Python 3.10-3.13.

Each of the 12 pairs is resolved by uv (pinned in requirements.txt) against the package index with
``--only-binary :all:``, for that platform and Python, from this machine: uv reads the index's
wheel tags, so a pin without a wheel for a pair fails its resolution. uv keeps what it fetched in its
cache (``~/.cache/uv``) and runs 4 of the 12 at a time. A test skips only when the index cannot be reached.

Also here: :func:`labkit.bench.pybullet_build`, the build that ``python -m labkit bench env`` names.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYTHONS = ("3.10", "3.11", "3.12", "3.13")
#: pair name -> (uv's --python-platform, extra environment). glibc 2.28+ is what pybullet-arm64's
#: and torch's Linux wheels need (Ubuntu 20.04 has 2.31, Colab more). uv's aarch64-apple-darwin
#: assumes macOS 13 unless MACOSX_DEPLOYMENT_TARGET says otherwise; pybullet-arm64's 3.13 wheel is
#: macosx_14_0_arm64.
PLATFORMS = {
    "linux-x86_64": ("x86_64-manylinux_2_28", {}),
    "macos14-arm64": ("aarch64-apple-darwin", {"MACOSX_DEPLOYMENT_TARGET": "14.0"}),
    "windows-x86_64": ("x86_64-pc-windows-msvc", {}),
}
PAIRS = [(platform, python) for platform in PLATFORMS for python in PYTHONS]
#: What uv prints when it could not talk to the index (as opposed to "No solution found").
NETWORK_ERRORS = ("error sending request", "Failed to fetch", "Request failed after", "dns error",
                  "client error (Connect)", "operation timed out", "Could not connect")


def _index_url() -> str:
    """The index uv will ask: its own setting where there is one (uv ignores pip's configuration)."""
    return (os.environ.get("UV_DEFAULT_INDEX") or os.environ.get("UV_INDEX_URL") or "https://pypi.org/simple").rstrip("/")


def _uv() -> list[str]:
    """uv from the pinned ``uv`` package (``python -m uv``), else a ``uv`` on PATH."""
    if importlib.util.find_spec("uv") is not None:
        return [sys.executable, "-m", "uv"]
    if shutil.which("uv"):
        return [shutil.which("uv")]
    pytest.fail("uv is not installed: requirements.txt pins it (pip install -r requirements.txt)")


def wheel_less_packages(uv_output: str) -> list[str]:
    """The packages uv's failed resolution names as having no usable wheel, in order."""
    names = re.findall(r"Wheels are required for `([^`]+)`", uv_output)
    names += re.findall(r"([A-Za-z0-9][A-Za-z0-9._-]*)(?:[=<>!~]=?[^\s,]+)? has no (?:usable )?wheels", uv_output)
    return list(dict.fromkeys(names))


def relevant_lines(uv_output: str) -> str:
    """uv's error, without its warnings about Python downloads and the like."""
    lines = [line for line in uv_output.splitlines()
             if line.strip() and not line.startswith("warning:") and "python-build-standalone" not in line]
    return "\n".join(lines[-20:])


def resolved_pins(uv_output: str) -> dict[str, str]:
    """``name -> version`` from ``uv pip compile``'s output (names lower-case, ``_`` and ``.`` as ``-``)."""
    pins = {}
    for line in uv_output.splitlines():
        match = re.match(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", line)
        if match:
            pins[re.sub(r"[-_.]+", "-", match.group(1)).lower()] = match.group(2)
    return pins


@pytest.fixture(scope="module")
def index_reachable() -> None:
    """Skip (not fail) where the index cannot be reached: a network failure, not a missing wheel."""
    url = f"{_index_url()}/pybullet/"
    try:
        with urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=10):
            pass
    except urllib.error.HTTPError:
        pass  # the index answered
    except (urllib.error.URLError, OSError) as error:
        pytest.skip(f"the package index cannot be reached ({url}: {error}); nothing was resolved")


@pytest.fixture(scope="module")
def requirements_without_labkit(tmp_path_factory) -> Path:
    """requirements.txt less its ``-e .`` line (labkit itself is not on the index)."""
    lines = (REPO / "requirements.txt").read_text(encoding="utf-8").splitlines()
    kept = [line for line in lines if not re.match(r"^\s*(-e|--editable)\s", line)]
    path = tmp_path_factory.mktemp("wheels") / "requirements.txt"
    path.write_text("\n".join(kept) + "\n", encoding="utf-8")
    return path


def compile_for(requirements: Path, platform: str, python: str) -> subprocess.CompletedProcess:
    uv_platform, extra = PLATFORMS[platform]
    env = {**os.environ, "UV_PYTHON_DOWNLOADS": "never", "NO_COLOR": "1", **extra}
    command = [*_uv(), "pip", "compile", str(requirements), "--python-platform", uv_platform,
               "--python-version", python, "--only-binary", ":all:", "--python", sys.executable,
               "--no-header", "--no-annotate"]
    return subprocess.run(command, cwd=requirements.parent, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def resolutions(index_reachable, requirements_without_labkit):
    """All 12 resolutions, 4 at a time: each mostly waits on the index (uv revalidates each cached
    page with a request), so side by side they are quicker (12 one after another: about 40 s)."""
    with ThreadPoolExecutor(max_workers=4) as pool:
        yield {pair: pool.submit(compile_for, requirements_without_labkit, *pair) for pair in PAIRS}


@pytest.mark.parametrize(("platform", "python"), PAIRS, ids=[f"{p}-py{v}" for p, v in PAIRS])
def test_requirements_resolve_to_wheels_only(platform, python, resolutions):
    result = resolutions[platform, python].result()
    pair = f"{platform} (uv {PLATFORMS[platform][0]}), Python {python}"
    if result.returncode != 0:
        output = result.stderr + result.stdout
        if "No solution found" not in output and any(text in output for text in NETWORK_ERRORS):
            pytest.skip(f"{pair}: uv could not reach the index:\n{relevant_lines(output)}")
        missing = wheel_less_packages(output)
        pytest.fail(f"{pair}: requirements.txt does not install from wheels alone; "
                    f"no wheel for: {', '.join(missing) or '(see uv)'}\n{relevant_lines(output)}", pytrace=False)
    pins = resolved_pins(result.stdout)
    official = platform == "linux-x86_64" and python in ("3.10", "3.11")
    wanted, other = (("pybullet", "3.2.7"), "pybullet-arm64") if official else (("pybullet-arm64", "3.2.8"), "pybullet")
    assert pins.get(wanted[0]) == wanted[1], (pair, wanted, {k: v for k, v in pins.items() if "pybullet" in k})
    assert other not in pins, (pair, f"both pybullet builds resolved: {other}=={pins[other]}")


def test_uv_error_text_is_read_for_the_wheel_less_package():
    """(uv 0.13's words, from resolving pybullet==3.2.7 for Windows.)"""
    output = ("warning: The requested Python version 3.12 is not available; 3.11.7 will be used to build dependencies instead.\n"
              "error: No solution found when resolving dependencies\n"
              "  cause: Because pybullet==3.2.7 has no usable wheels and you require pybullet==3.2.7, we can conclude "
              "that your requirements are unsatisfiable.\n\n"
              "hint: Wheels are required for `pybullet` because building from source is disabled for all packages "
              "(i.e., with `--no-build`)\n")
    assert wheel_less_packages(output) == ["pybullet"]
    assert relevant_lines(output).startswith("error: No solution found")
    assert "pybullet==3.2.7 has no usable wheels" in relevant_lines(output)


def test_pybullet_build_names_the_distribution_that_holds_the_module():
    from labkit.bench import PYBULLET_DISTRIBUTIONS, pybullet_build

    name, version = pybullet_build()
    assert name in PYBULLET_DISTRIBUTIONS, name
    assert version == importlib.metadata.version(name)
    import pybullet

    files = {Path(importlib.metadata.distribution(name).locate_file(f)).resolve()
             for f in importlib.metadata.distribution(name).files}
    assert Path(pybullet.__file__).resolve() in files


def test_pybullet_build_without_a_record_of_the_module(monkeypatch):
    """A pybullet from outside pip (no file list names it): the first distribution installed, else unknown."""
    from labkit import bench

    real = importlib.metadata.distribution

    class NoFiles:
        def __init__(self, dist):
            self.metadata, self.version, self.files = dist.metadata, dist.version, None

    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: NoFiles(real(name)))
    name, version = bench.pybullet_build()
    assert (name, version) == (name, importlib.metadata.version(name)) and name in bench.PYBULLET_DISTRIBUTIONS

    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    monkeypatch.setattr(importlib.metadata, "packages_distributions", lambda: {})
    assert bench.pybullet_build() == ("unknown", "")
