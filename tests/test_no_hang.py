"""collect_demos(workers=2) ends however it is called: an unguarded script, code on stdin, Ctrl-C.

A homework script that called ``collect_demos(..., workers=2)`` without an
``if __name__ == "__main__":`` guard, or was piped to ``python -``, used to never end: each spawned
worker re-ran the script and died, and ``multiprocessing.Pool`` started another, forever. Each
case here runs in a subprocess under a timeout, so a regression fails instead of hanging.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from processes import session_processes  # tests/processes.py

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 120  # each run below takes a few seconds (two 16x32 episodes); a hang hits this
TOP_LEVEL = "top level of the script ran"

#: A homework script with no __main__ guard: collect_demos at top level, with two workers.
UNGUARDED = textwrap.dedent(f"""
    import labkit
    print({TOP_LEVEL!r}, flush=True)
    ds = labkit.collect_demos("demos", 2, workers=2, image_size=(16, 32))
    print("kept attempts", ds.attempts.tolist(), "workers", ds.summary.worker_processes)
""")


def run_python(args: list[str], cwd: Path, stdin: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    try:
        return subprocess.run([sys.executable, *args], cwd=cwd, input=stdin, capture_output=True, text=True,
                              timeout=TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired as error:
        pytest.fail(f"python {' '.join(args)} did not end within {TIMEOUT_S} s (it hangs); stderr:\n"
                    f"{(error.stderr or b'')[-3000:]!r}")


def assert_collected(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0, done.stderr[-3000:]
    assert "kept attempts [0, 1] workers 2" in done.stdout, done.stdout
    # the workers did not run the script again: its top level printed once, in the parent
    assert done.stdout.count(TOP_LEVEL) == 1, done.stdout


def test_an_unguarded_script_with_two_workers_collects(tmp_path):
    (tmp_path / "homework.py").write_text(UNGUARDED)
    assert_collected(run_python(["homework.py"], tmp_path))


def test_code_piped_to_python_on_stdin_collects(tmp_path):
    assert_collected(run_python(["-"], tmp_path, stdin=UNGUARDED))


def test_workers_that_rerun_an_unguarded_script_stop_at_once_and_name_the_guard(tmp_path):
    """Were the workers to run the script again (as multiprocessing does by default), the run ends
    within seconds with an error that names the fix, instead of starting workers forever."""
    script = "import contextlib\nimport labkit.episodes\nlabkit.episodes.main_not_rerun = contextlib.nullcontext\n"
    (tmp_path / "homework.py").write_text(script + UNGUARDED)
    start = time.monotonic()
    done = run_python(["homework.py"], tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr[-3000:]
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("labkit.demos.WorkersDiedError: collect_demos: its worker processes died"), last
    assert 'if __name__ == "__main__":' in last and "workers=1" in last, last
    # each worker says why it stopped, in its own traceback through the script
    assert "collect_demos was called while a new process was starting" in done.stderr, done.stderr
    assert not list((tmp_path / "demos").glob("episode_*.npz"))
    assert time.monotonic() - start < TIMEOUT_S


def test_a_finished_collection_leaves_no_worker_running(tmp_path):
    import multiprocessing
    import threading

    from labkit.dataset import collect_demos

    ds = collect_demos(tmp_path / "d", 2, workers=2, image_size=(16, 32))
    assert ds.attempts.tolist() == [0, 1] and ds.summary.worker_processes == 2 and ds.summary.worker_peak_rss_mib
    assert multiprocessing.active_children() == []
    assert not [t for t in threading.enumerate() if "ExecutorManager" in type(t).__name__]




@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_ctrl_c_stops_the_collection_and_its_workers(tmp_path):
    """Ctrl-C in a terminal: SIGINT to the whole foreground process group."""
    script = UNGUARDED.replace('"demos", 2,', '"demos", 500,')
    (tmp_path / "homework.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    # SIGINT at its default in the script, as in a terminal: a command started in the background
    # (`pytest … &`, as .ci/run starts its parts) inherits SIGINT ignored, and then so would the script
    proc = subprocess.Popen([sys.executable, "homework.py"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None and not list(tmp_path.glob("demos/episode_*")):
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        assert len(session_processes(proc.pid)) >= 3  # the script, its two workers (and spawn's resource tracker)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode != 0 and err.rstrip().endswith("KeyboardInterrupt"), err[-3000:]
    assert err.count("Traceback") == 1, err  # the script's; the workers leave Ctrl-C to it
    deadline = time.monotonic() + 10
    while session_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session_processes(proc.pid) == []  # no worker outlives it
