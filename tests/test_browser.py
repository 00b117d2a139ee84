"""End to end in a real browser: JupyterLab and Jupyter Notebook, the instruction panel, Run, the replay.

Why: tests/test_widgets.py drives the widgets' Python half; only a browser shows that the
JavaScript half draws them and sends a student's typing and clicks back to the kernel. This test
starts each front-end a student may open the course in, JupyterLab (``jupyter lab``) and Jupyter
Notebook 7 (``jupyter notebook``, the ``notebook`` package), on a free localhost port with a token,
in a temporary copy of ``tests/browser/widget_demo.ipynb``, and drives Debian's ``chromium`` with
Playwright (the Python package, pointed at the system browser: no browser download). It runs the
notebook, types an instruction into the panel's text box, presses Run, finds the replay's image and
its success banner, and, in JupyterLab, keeps two screenshots for the README (``docs/screenshots/``).
The pre-7 "classic" Notebook (``nbclassic``) is not tested.

It skips, saying why, only where no browser can start: no chromium at :data:`CHROMIUM`
(``apt-get install chromium``; ``.ci/run`` does this) or a chromium that will not launch. Anything
after the browser starts is a failure, reported with a screenshot and the server's log.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import nbformat
import pytest

from labkit.atomic import atomic_write

REPO = Path(__file__).resolve().parents[1]
DEMO_NOTEBOOK = REPO / "tests" / "browser" / "widget_demo.ipynb"
SCREENSHOTS = REPO / "docs" / "screenshots"
#: The system browser (Debian: ``apt-get install chromium``); LABKIT_CHROMIUM points elsewhere.
CHROMIUM = Path(os.environ.get("LABKIT_CHROMIUM", "/usr/bin/chromium"))
#: Headless in a closed network: without the background-networking flags chromium's own
#: connections are refused and it stalls; no sandbox because CI runs as root.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1100, "height": 900}
#: What the test types; the notebook's own cell replays another instruction, so the banner changes.
TYPED_INSTRUCTION = "put the blue flower into the yellow box"
NOTEBOOK_INSTRUCTION = "put the red block into the green bowl"
#: Generous waits: this is a test on a shared 2-core machine, not the simulator.
SERVER_POLL_S = 0.5
SERVER_POLLS = 240  # 2 minutes for JupyterLab to answer
PAGE_TIMEOUT_MS = 180_000  # JupyterLab's page, the kernel, `import labkit`
RUN_TIMEOUT_MS = 120_000  # one oracle episode at 64x128 takes about 0.1 s of it
SHUTDOWN_TIMEOUT_S = 30
#: The front-ends: the module that starts its server, its app's name for options, a notebook's URL.
FRONT_ENDS = {
    "jupyterlab": ("jupyterlab", "LabApp", "lab/tree/{name}"),
    "notebook": ("notebook", "JupyterNotebookApp", "notebooks/{name}"),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def browser():
    """The system chromium under Playwright, or a skip that says why it cannot start."""
    if not CHROMIUM.exists():
        pytest.skip(f"chromium not found at {CHROMIUM}: apt-get install chromium (or set LABKIT_CHROMIUM)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the playwright package is missing; it is pinned in requirements.txt: "
                    "pip install -r requirements.txt (it drives the system chromium: no `playwright install`)")
    with sync_playwright() as playwright:
        try:
            launched = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        except Exception as error:  # playwright raises its own Error, with chromium's output in it
            lines = [line.strip() for line in str(error).splitlines() if line.strip() and "<launching>" not in line]
            pytest.skip(f"chromium at {CHROMIUM} is installed but cannot start here: {' | '.join(lines)[:400]}")
        yield launched
        launched.close()


class JupyterLab:
    """A JupyterLab (or Notebook) server of our own: temporary folders, a free port, a token, shut down after."""

    def __init__(self, root: Path, scratch: Path, front_end: str = "jupyterlab") -> None:
        module, app, self.notebook_path = FRONT_ENDS[front_end]
        self.front_end = front_end
        self.port = free_port()
        self.token = os.urandom(16).hex()
        self.log_path = scratch / "jupyterlab.log"
        dirs = {name: scratch / name for name in ("config", "settings", "workspaces", "runtime")}
        for folder in dirs.values():
            folder.mkdir(parents=True)
        # no toasts (news, update checks) over the widgets in the screenshots
        notification = dirs["settings"] / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings"
        notification.parent.mkdir(parents=True)
        notification.write_text(json.dumps({"fetchNews": "false", "checkForUpdates": False,
                                            "doNotDisturbMode": True}))
        env = dict(os.environ, JUPYTER_CONFIG_DIR=str(dirs["config"]), JUPYTERLAB_SETTINGS_DIR=str(dirs["settings"]),
                   JUPYTERLAB_WORKSPACES_DIR=str(dirs["workspaces"]), JUPYTER_RUNTIME_DIR=str(dirs["runtime"]),
                   # the kernel runs in the temporary folder and must import this checkout's labkit
                   PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p))
        command = [sys.executable, "-m", module, "--no-browser", "--ServerApp.ip=127.0.0.1",
                   f"--ServerApp.port={self.port}", "--ServerApp.port_retries=0",
                   f"--IdentityProvider.token={self.token}", f"--ServerApp.root_dir={root}",
                   f"--{app}.expose_app_in_browser=True", "--ServerApp.terminals_enabled=False"]
        if front_end == "jupyterlab":  # Notebook 7 has neither
            command += ["--LabApp.news_url=None", "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            command.append("--allow-root")  # CI containers run as root
        self._log = open(self.log_path, "wb")
        self.process = subprocess.Popen(command, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=root)
        self.url = f"http://127.0.0.1:{self.port}"

    def api(self, path: str, method: str = "GET") -> int:
        request = urllib.request.Request(f"{self.url}{path}", method=method,
                                         headers={"Authorization": f"token {self.token}"})
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status

    def wait_until_up(self) -> None:
        for _ in range(SERVER_POLLS):
            if self.process.poll() is not None:
                raise AssertionError(f"JupyterLab exited with {self.process.returncode}:\n{self.log_tail()}")
            try:
                if self.api("/api/status") == 200:
                    return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(SERVER_POLL_S)
        raise AssertionError(f"JupyterLab did not answer in {SERVER_POLLS} polls:\n{self.log_tail()}")

    def log_tail(self, lines: int = 40) -> str:
        self._log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def shutdown(self) -> None:
        """Ask the server to stop (it stops its kernels), then make sure it has."""
        try:
            self.api("/api/shutdown", method="POST")
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        try:
            self.process.wait(timeout=SHUTDOWN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self._log.close()


@pytest.fixture(params=list(FRONT_ENDS))
def lab(request, tmp_path):
    """A server of each front-end (``lab.front_end``), serving a clean copy of the demo notebook."""
    front_end = request.param
    try:
        __import__(FRONT_ENDS[front_end][0])
    except ImportError:
        pytest.fail(f"the {front_end} package is missing; it is pinned in requirements.txt: "
                    "pip install -r requirements.txt")
    root = tmp_path / "notebooks"
    root.mkdir()
    nb = nbformat.read(DEMO_NOTEBOOK, as_version=4)
    for cell in nb.cells:  # start clean: no stored outputs to confuse the page
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nbformat.write(nb, root / DEMO_NOTEBOOK.name)
    server = JupyterLab(root, tmp_path / "jupyter", front_end)
    try:
        server.wait_until_up()
        yield server
    finally:
        server.shutdown()


def save_screenshot(locator, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / name
    with atomic_write(path) as file:
        file.write(locator.screenshot(animations="disabled", caret="hide"))
    return path


def test_type_an_instruction_run_it_and_see_the_replay(browser, lab, tmp_path):
    from playwright.sync_api import expect

    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(PAGE_TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.goto(f"{lab.url}/{lab.notebook_path.format(name=DEMO_NOTEBOOK.name)}?token={lab.token}")
        # window.jupyterapp (expose_app_in_browser): run the notebook once its kernel is ready
        page.wait_for_function("() => { const nb = window.jupyterapp?.shell.currentWidget;"
                               " return nb?.sessionContext?.isReady && nb.content?.widgets?.length > 0; }")
        page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")

        panel = page.locator(".labkit-panel")
        banner = panel.locator(".labkit-banner")
        expect(banner).to_contain_text(NOTEBOOK_INSTRUCTION, timeout=PAGE_TIMEOUT_MS)  # both cells ran

        box = panel.locator(".labkit-instruction input")
        box.fill("")
        box.press_sequentially(TYPED_INSTRUCTION)
        panel.locator("button.labkit-run").click()  # the box sends its text when it loses focus

        expect(banner).to_contain_text(TYPED_INSTRUCTION, timeout=RUN_TIMEOUT_MS)
        expect(banner).to_contain_text("success")
        image = panel.locator("img.labkit-replay-image")
        expect(image).to_be_visible()
        assert image.evaluate("img => img.complete && img.naturalWidth > 0"), "the replay image did not load"
        step_info = panel.locator(".labkit-step-info")
        expect(step_info).to_contain_text("step 0 of 4")
        expect(panel.locator(".labkit-message")).to_have_text("")
        expect(panel.locator(".labkit-controls select").first).to_have_value("blue")  # the text set the dropdowns
        if lab.front_end == "jupyterlab":  # the README's pictures: one front-end, always the same one
            save_screenshot(panel.locator(".labkit-controls"), "instruction_panel.png")

        first_frame = image.get_attribute("src")
        # a click halfway along the slider's track: step 2 of 0-4 (arrow keys work in JupyterLab,
        # but Notebook 7 keeps them for its own shortcuts)
        track = panel.locator(".labkit-step-slider .noUi-target").bounding_box()
        page.mouse.click(track["x"] + track["width"] / 2, track["y"] + track["height"] / 2)
        expect(step_info).to_contain_text("step 2 of 4", timeout=RUN_TIMEOUT_MS)
        expect(step_info).to_contain_text("holding the blue flower")
        assert image.get_attribute("src") != first_frame, "moving the slider did not change the picture"
        assert page.get_by_text("Error displaying widget").count() == 0
        if lab.front_end == "jupyterlab":
            save_screenshot(panel.locator(".labkit-replay"), "rollout_replay.png")

        panel.locator(".labkit-play button").first.click()  # play: the browser steps the slider on
        expect(step_info).to_contain_text("episode over: success", timeout=RUN_TIMEOUT_MS)
    except Exception as error:
        page.screenshot(path=str(tmp_path / "failure.png"))
        raise AssertionError(f"{error}\npage errors: {errors}\nscreenshot: {tmp_path / 'failure.png'}\n"
                             f"{lab.front_end} log:\n{lab.log_tail()}") from error
    finally:
        page.close()
    if lab.front_end == "jupyterlab":
        assert all((SCREENSHOTS / name).stat().st_size > 0 for name in ("instruction_panel.png", "rollout_replay.png"))

