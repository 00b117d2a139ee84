"""Widgets: type an instruction, watch the robot try it, scrub back through what it saw.

Two ``ipywidgets`` boxes, used in notebooks 06 and 07:

* :class:`InstructionPanel` — a text box for the instruction (checked with
  :func:`labkit.parse_instruction`; a bad one shows its error message in the panel, never a
  traceback), dropdowns for the object's and the container's color and shape that fill the box,
  the number of distractors, the seed, who acts (the oracle or a loaded policy), a Run button and
  a progress bar. Run rolls one episode out and shows it in a :class:`RolloutReplay` below.
* :class:`RolloutReplay` — any recorded :class:`labkit.rollouts.Rollout` (oracle, policy, or
  loaded from disk): both camera views side by side with an optional mask overlay, play/pause and
  a step slider, the action taken at each step, the end-effector state, and a success or failure
  banner. :meth:`RolloutReplay.save` (and :func:`save_animation`) writes a GIF or an MP4 for a
  report.

Why each box also carries a static picture: where no widget frontend runs (``pytest --nbval``,
a notebook viewer, an exported page) a widget is just a model id. Displaying either box puts
three representations into the one output — the live widget (what JupyterLab and the classic
Notebook show), a PNG film strip of the rollout (what a static viewer shows) and a short
``text/plain`` summary that is the same on every run, so nbval compares only that (it never
compares widget views or PNGs).

GIF needs only Pillow. MP4 needs the ``ffmpeg`` program on the PATH (Debian/Ubuntu:
``apt-get install ffmpeg``; conda: ``conda install ffmpeg``); labkit adds no Python dependency
for it, and saving an ``.mp4`` without ffmpeg raises an error that says so.
"""

from __future__ import annotations

import base64
import html
import io
import math
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import ipywidgets as widgets
import numpy as np

from labkit import catalog, viz
from labkit.argcheck import int_in_range, positive_int
from labkit.atomic import atomic_write
from labkit.catalog import Instruction, InstructionError, format_instruction, parse_instruction
from labkit.env import DEFAULT_IMAGE_SIZE_PX, MAX_DISTRACTORS, PutInEnv
from labkit.oracle import Oracle, describe_action
from labkit.rollouts import ACTIONS_PER_EPISODE, Rollout
from labkit.rollouts import rollout as roll_out
from labkit.tasks import DEFAULT_DISTRACTORS, Task

__all__ = ["InstructionPanel", "RolloutReplay", "save_animation", "SAVE_FORMATS", "DEFAULT_INSTRUCTION"]

#: The instruction a new panel starts with.
DEFAULT_INSTRUCTION = "put the cyan star into the pink pan"
#: How long each step shows when the replay plays, and in a saved GIF or MP4, milliseconds.
FRAME_DURATION_MS = 600
#: A saved animation holds its last frame this many frame durations, so the outcome can be read.
LAST_FRAME_HOLD = 3
#: The replay enlarges small renders by a whole factor until each view is at least this tall.
REPLAY_MIN_HEIGHT_PX = 128
#: Resolution of the static film strip stored beside a widget (small: it lives in the notebook).
FALLBACK_DPI = 60
#: Largest seed a panel accepts (NumPy seeds are 32-bit).
MAX_SEED = 2**32 - 1
#: File types a rollout can be saved as, and what each needs.
SAVE_FORMATS = {".gif": "Pillow (installed with labkit)", ".mp4": "the ffmpeg program on the PATH"}
#: Who can act in a panel.
ORACLE, POLICY = "oracle", "policy"
#: Banner colors (background, text) for the two outcomes.
SUCCESS_COLORS = ("#d4edda", "#155724")
FAILURE_COLORS = ("#f8d7da", "#721c24")
ERROR_COLOR = "#b00020"


# --------------------------------------------------------------------------- rollouts as pictures


def _check_rollout(rollout: Rollout) -> Rollout:
    """A rollout the replay can show: a ``Rollout`` with frames and one action between each two."""
    if not isinstance(rollout, Rollout):
        raise TypeError(f"a replay shows a labkit.rollouts.Rollout (or the path of one saved with "
                        f"Rollout.save), got {type(rollout).__name__}")
    if not rollout.observations:
        raise ValueError("this rollout has no observations (frames) to replay; a rollout holds the first "
                         "observation and one more after each action")
    if len(rollout.actions) != len(rollout.observations) - 1:
        raise ValueError(f"a rollout holds one action between each two observations: {len(rollout.observations)} "
                         f"observations need {len(rollout.observations) - 1} actions, got {len(rollout.actions)}")
    return rollout


def _as_rollout(rollout: Rollout | str | Path) -> Rollout:
    if isinstance(rollout, (str, Path)):
        return _check_rollout(Rollout.load(rollout))
    return _check_rollout(rollout)


def replay_scale(image_height_px: int) -> int:
    """The whole enlargement that makes a view at least :data:`REPLAY_MIN_HEIGHT_PX` tall."""
    return max(1, math.ceil(REPLAY_MIN_HEIGHT_PX / image_height_px))


def _ee_state(rollout: Rollout, t: int) -> list[int]:
    return np.asarray(rollout.observations[t]["ee_state"]).round().astype(int).tolist()


def cup_text(rollout: Rollout, t: int) -> str:
    """The suction cup at step ``t`` in words: ``empty`` or ``holding the cyan star``."""
    if _ee_state(rollout, t) != [0, 1]:
        return "empty"
    held = rollout.infos[t].get("holding") if t < len(rollout.infos) else None  # info["holding"] names the item
    return f"holding the {held}" if held else "holding"


def end_effector_text(rollout: Rollout, t: int) -> str:
    """The end-effector state at step ``t``: ``empty [1, 0]`` or ``holding the cyan star [0, 1]``."""
    return f"{cup_text(rollout, t)} {_ee_state(rollout, t)}"


def step_caption(rollout: Rollout, t: int) -> str:
    """The caption of frame ``t`` in a saved animation: step, cup state, and the outcome at the end."""
    last = len(rollout.observations) - 1
    caption = f"step {t}/{last} · {cup_text(rollout, t)}"
    return f"{caption} · {viz.rollout_outcome(rollout)}" if t == last else caption


def _check_duration(frame_duration_ms: int) -> int:
    return positive_int(frame_duration_ms, "frame_duration_ms (a whole number of milliseconds)")


def save_animation(rollout: Rollout | str | Path, path: str | Path, mask_overlay: bool = False,
                   frame_duration_ms: int = FRAME_DURATION_MS) -> Path:
    """Write a rollout as an animated ``.gif`` or ``.mp4`` (atomic); returns the path.

    Each frame is :func:`labkit.viz.replay_frame` (both views, captioned with the step, the cup
    state and, on the last frame, the outcome). GIF is written by Pillow; MP4 by the ``ffmpeg``
    program, which must be on the PATH (a clear error says how to install it otherwise).
    """
    rollout = _as_rollout(rollout)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SAVE_FORMATS:
        valid = "; ".join(f"{ext} (needs {need})" for ext, need in SAVE_FORMATS.items())
        raise ValueError(f"cannot save a rollout as {path.name!r}: the file name must end in one of {valid}")
    frame_duration_ms = _check_duration(frame_duration_ms)
    scale = replay_scale(rollout.observations[0]["rgb_top"].shape[0])
    frames = [viz.replay_frame(obs, mask_overlay, scale, caption=step_caption(rollout, t))
              for t, obs in enumerate(rollout.observations)]
    if suffix == ".gif":
        _save_gif(frames, path, frame_duration_ms)
    else:
        _save_mp4(frames, path, frame_duration_ms)
    return path


def _save_gif(frames: list[np.ndarray], path: Path, frame_duration_ms: int) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    durations = [frame_duration_ms] * (len(images) - 1) + [frame_duration_ms * LAST_FRAME_HOLD]
    with atomic_write(path) as file:
        images[0].save(file, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)


def _save_mp4(frames: list[np.ndarray], path: Path, frame_duration_ms: int) -> None:
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise RuntimeError("saving an .mp4 needs the ffmpeg program on the PATH, and none was found: install it "
                           "(Debian/Ubuntu: apt-get install ffmpeg; macOS: brew install ffmpeg; conda: conda install "
                           "ffmpeg), or save a .gif, which needs nothing more")
    frames = frames + [frames[-1]] * (LAST_FRAME_HOLD - 1)
    height, width = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rollout.mp4"
        command = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                   "-s", f"{width}x{height}", "-framerate", f"{1000.0 / frame_duration_ms:.6f}", "-i", "-",
                   # H.264 in yuv420p (what every player reads) needs an even width and height
                   "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-pix_fmt", "yuv420p", str(out)]
        done = subprocess.run(command, input=np.stack(frames).tobytes(), capture_output=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"ffmpeg could not write the MP4 (exit {done.returncode}): "
                               f"{done.stderr.decode(errors='replace').strip()[-500:]}")
        with atomic_write(path) as file:
            file.write(out.read_bytes())


def _png_base64(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=FALLBACK_DPI)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _bundle_with_fallback(bundle: dict[str, Any], summary: str, rollout: Rollout | None) -> dict[str, Any]:
    """A widget's display data plus a stable text summary and, when there is a rollout, its film strip."""
    bundle = dict(bundle)
    bundle["text/plain"] = summary
    if rollout is not None:
        bundle["image/png"] = _png_base64(viz.rollout_film_strip(rollout))
    return bundle


def _error_html(message: str) -> str:
    return f'<span style="color:{ERROR_COLOR}">{html.escape(message)}</span>'


# --------------------------------------------------------------------------- the replay


class RolloutReplay(widgets.VBox):
    """Scrub through a recorded rollout: both views, the action at each step, the outcome.

    ``RolloutReplay(rollout)`` takes a :class:`labkit.rollouts.Rollout` or the path of one saved
    with ``Rollout.save``. Assign ``replay.rollout = other`` to show another one in the same place.
    Its parts are attributes, so code (and tests) can drive it as a student would: ``slider``
    (the step shown), ``play``, ``mask_overlay`` (a checkbox), ``image``, ``step_info``, ``banner``,
    ``save_path`` with ``save_button`` and ``save_message``.

    Show each replay once on a page: ipywidgets' Play control keeps its timer per page view, and
    with two views of one replay the second view pauses it after a single step. For a second look,
    make a second ``RolloutReplay(rollout)``.
    """

    def __init__(self, rollout: Rollout | str | Path, mask_overlay: bool = False,
                 frame_duration_ms: int = FRAME_DURATION_MS) -> None:
        frame_duration_ms = _check_duration(frame_duration_ms)
        self.banner = widgets.HTML()
        self.banner.add_class("labkit-banner")
        self.image = widgets.Image(format="png", layout=widgets.Layout(max_width="100%"))
        self.image.add_class("labkit-replay-image")
        self.play = widgets.Play(min=0, max=0, step=1, interval=frame_duration_ms, description="play")
        self.play.add_class("labkit-play")
        self.slider = widgets.IntSlider(min=0, max=0, description="step", continuous_update=True)
        self.slider.add_class("labkit-step-slider")
        self._play_link = widgets.jslink((self.play, "value"), (self.slider, "value"))  # plays in the browser
        self.mask_overlay = widgets.Checkbox(value=bool(mask_overlay), description="mask overlay", indent=False)
        self.step_info = widgets.HTML()
        self.step_info.add_class("labkit-step-info")
        self.save_path = widgets.Text(value="rollout.gif", description="save as",
                                      placeholder="rollout.gif or rollout.mp4")
        self.save_button = widgets.Button(description="Save", icon="download",
                                          tooltip="write the rollout as a GIF or MP4 (the file name decides)")
        self.save_message = widgets.HTML()
        self._frame_duration_ms = frame_duration_ms
        self._pngs: dict[tuple[int, bool], bytes] = {}
        self._rollout: Rollout = _as_rollout(rollout)
        super().__init__([
            self.banner,
            self.image,
            widgets.HBox([self.play, self.slider, self.mask_overlay]),
            self.step_info,
            widgets.HBox([self.save_path, self.save_button, self.save_message]),
        ])
        self.add_class("labkit-replay")
        self.slider.observe(lambda change: self._show_step(), names="value")
        self.mask_overlay.observe(lambda change: self._show_step(), names="value")
        self.save_button.on_click(lambda button: self._save_clicked())
        self._show_rollout()

    # ------------------------------------------------------------------ what it shows

    @property
    def rollout(self) -> Rollout:
        """The rollout shown; assign another to replay it here instead."""
        return self._rollout

    @rollout.setter
    def rollout(self, value: Rollout | str | Path) -> None:
        self._rollout = _as_rollout(value)
        self._pngs.clear()
        self._show_rollout()

    @property
    def steps(self) -> int:
        """Number of actions in the rollout (the slider runs from 0 to this)."""
        return len(self._rollout.actions)

    def _show_rollout(self) -> None:
        r = self._rollout
        self.slider.value = 0
        self.play.value = 0
        self.slider.max = self.play.max = self.steps
        background, color = SUCCESS_COLORS if r.success else FAILURE_COLORS
        mark = "✔" if r.success else "✘"
        self.banner.value = (f'<div style="background:{background};color:{color};padding:4px 8px;'
                             f'border-radius:4px"><b>{mark} {html.escape(viz.rollout_outcome(r))}</b>'
                             f' — {html.escape(r.instruction)} (seed {r.seed}, {self.steps} action(s))</div>')
        self._show_step()

    def frame_png(self, t: int, mask_overlay: bool = False) -> bytes:
        """The PNG bytes of step ``t`` as the replay shows it (cached)."""
        key = (t, bool(mask_overlay))
        if key not in self._pngs:
            from PIL import Image

            obs = self._rollout.observations[t]
            frame = viz.replay_frame(obs, mask_overlay, replay_scale(obs["rgb_top"].shape[0]))
            buffer = io.BytesIO()
            Image.fromarray(frame).save(buffer, format="PNG")
            self._pngs[key] = buffer.getvalue()
        return self._pngs[key]

    def step_text(self, t: int) -> str:
        """What the replay writes under step ``t``: the cup state, then (a second line) the action taken there."""
        if t < self.steps:
            doing = f"action {t + 1} of {self.steps} taken here: {describe_action(self._rollout.actions[t])}"
        else:
            doing = f"episode over: {viz.rollout_outcome(self._rollout)}"
        return f"step {t} of {self.steps} · end effector: {end_effector_text(self._rollout, t)}\n{doing}"

    def _show_step(self) -> None:
        t = self.slider.value
        self.image.value = self.frame_png(t, self.mask_overlay.value)
        self.step_info.value = "<br>".join(html.escape(line) for line in self.step_text(t).split("\n"))

    # ------------------------------------------------------------------ saving

    def save(self, path: str | Path) -> Path:
        """Write the rollout as a ``.gif`` or ``.mp4`` for a report, with the mask overlay if it is on."""
        return save_animation(self._rollout, path, self.mask_overlay.value, self._frame_duration_ms)

    def _save_clicked(self) -> None:
        try:
            written = self.save(self.save_path.value.strip())
        except (ValueError, RuntimeError, OSError) as error:
            self.save_message.value = _error_html(str(error))
        else:
            self.save_message.value = html.escape(f"saved {written} ({written.stat().st_size // 1024} KiB)")

    # ------------------------------------------------------------------ display

    def summary(self) -> str:
        """One line that names the rollout and its outcome (the same on every run of a seeded episode)."""
        r = self._rollout
        return (f"RolloutReplay of {r.instruction!r} (seed {r.seed}): {viz.rollout_outcome(r)} after "
                f"{self.steps} action(s), {len(r.observations)} frames")

    def __repr__(self) -> str:
        return self.summary()

    def _repr_mimebundle_(self, **kwargs: Any) -> dict[str, Any]:
        return _bundle_with_fallback(super()._repr_mimebundle_(**kwargs), self.summary(), self._rollout)


# --------------------------------------------------------------------------- the instruction panel


def _policy_name(policy: Any) -> str:
    config = getattr(policy, "config", None)
    return getattr(config, "name", None) or type(policy).__name__


def _as_policy(policy: Any) -> Any:
    """``policy`` itself, or the checkpoint it names loaded; a clear error for anything that cannot act."""
    if isinstance(policy, (str, Path)):
        from labkit.checkpoints import load_policy  # torch only for a checkpoint: the oracle's panel runs without it

        policy = load_policy(policy)
    if policy is not None and not callable(getattr(policy, "act", None)):
        raise TypeError(f"policy must have act(history, instruction) -> action (a labkit Policy) or be a "
                        f"checkpoint path, got {type(policy).__name__}")
    return policy


def _check_choices(policy: Any, actor: str | None, n_distractors: int, seed: int) -> tuple[list[str], str, Task]:
    """The actors a panel offers, the one it starts with and its task; a clear error for a bad actor, count or seed."""
    actors = [ORACLE] + ([POLICY] if policy is not None else [])
    actor = actor or (POLICY if policy is not None else ORACLE)
    if actor not in actors:
        raise ValueError(f"actor must be one of {actors} (a policy acts only when one is given), got {actor!r}")
    task = Task(n_distractors=n_distractors)
    if isinstance(task.n_distractors, tuple):
        raise ValueError(f"n_distractors must be an integer from 0 to {MAX_DISTRACTORS} (a panel's box holds one "
                         f"count, not a range), got {n_distractors!r}")
    int_in_range(seed, "seed", 0, MAX_SEED)
    return actors, actor, task


class InstructionPanel(widgets.VBox):
    """Type an instruction (or pick it from dropdowns), press Run, watch the rollout.

    ``policy`` is anything with ``act(history, instruction) -> action`` (a :class:`labkit.Policy`)
    or the path of a checkpoint (loaded with :func:`labkit.load_policy`); without one only the
    oracle acts. A policy's episodes are rendered at the image size it was trained on
    (``policy.config.observation_size``), the oracle's at ``image_size``.

    Its parts are attributes, so code (and tests) can drive it as a student would: ``text``,
    ``object_color``, ``object_shape``, ``container_color``, ``container_shape``, ``distractors``,
    ``seed``, ``actor``, ``run_button``, ``progress``, ``status``, ``message``, and ``replay``
    (a :class:`RolloutReplay`, there after the first run). :meth:`run` does what the button does.
    The text box sends its text when Enter is pressed or it loses focus (so a half-typed sentence
    is not checked on every key).
    The panel already shows its replay: display a fresh ``RolloutReplay(panel.last_rollout)``
    elsewhere rather than ``panel.replay`` a second time (see :class:`RolloutReplay`).
    """

    def __init__(self, policy: Any = None, *, instruction: str = DEFAULT_INSTRUCTION,
                 n_distractors: int = DEFAULT_DISTRACTORS, seed: int = 0,
                 image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX, actor: str | None = None) -> None:
        policy = _as_policy(policy)
        actors, actor, self.task = _check_choices(policy, actor, n_distractors, seed)
        parsed = parse_instruction(instruction)
        self.policy = policy
        self.image_size = tuple(image_size)
        self.env: PutInEnv | None = None
        self.last_rollout: Rollout | None = None
        self.replay: RolloutReplay | None = None
        self._syncing = False
        self._build_controls(parsed, n_distractors, seed, actors, actor)
        super().__init__([self._controls_layout()])
        self.add_class("labkit-panel")
        self._wire_observers()

    def _build_controls(self, parsed: Instruction, n_distractors: int, seed: int, actors: list[str],
                        actor: str) -> None:
        """The panel's widgets, as attributes: the instruction, its dropdowns, the settings, Run and the readouts."""
        self.text = widgets.Text(value=parsed.text, description="instruction", continuous_update=False,
                                 placeholder=catalog.TEMPLATE, layout=widgets.Layout(width="34em"))
        self.text.add_class("labkit-instruction")
        self.object_color = widgets.Dropdown(options=catalog.OBJECT_COLORS, value=parsed.pick[0],
                                             description="object", layout=widgets.Layout(width="13em"))
        self.object_shape = widgets.Dropdown(options=catalog.OBJECT_SHAPES, value=parsed.pick[1],
                                             layout=widgets.Layout(width="10em"))
        self.container_color = widgets.Dropdown(options=catalog.CONTAINER_COLORS, value=parsed.place[0],
                                                description="into", layout=widgets.Layout(width="13em"))
        self.container_shape = widgets.Dropdown(options=catalog.CONTAINER_SHAPES, value=parsed.place[1],
                                                layout=widgets.Layout(width="8em"))
        self.distractors = widgets.BoundedIntText(value=n_distractors, min=0, max=MAX_DISTRACTORS,
                                                  description="distractors", layout=widgets.Layout(width="11em"))
        self.seed = widgets.BoundedIntText(value=seed, min=0, max=MAX_SEED, description="seed",
                                           layout=widgets.Layout(width="13em"))
        labels = {ORACLE: "the oracle", POLICY: f"policy ({_policy_name(self.policy)})"}
        self.actor = widgets.Dropdown(options=[(labels[a], a) for a in actors], value=actor,
                                      description="who acts", layout=widgets.Layout(width="18em"))
        self.run_button = widgets.Button(description="Run", button_style="primary", icon="play")
        self.run_button.add_class("labkit-run")
        self.progress = widgets.IntProgress(value=0, min=0, max=ACTIONS_PER_EPISODE, description="actions")
        self.status = widgets.HTML("press Run to roll one episode out")
        self.message = widgets.HTML()
        self.message.add_class("labkit-message")

    def _controls_layout(self) -> widgets.VBox:
        """The controls in rows: the text, the dropdowns, the settings and Run, the progress, the message."""
        controls = widgets.VBox([
            self.text,
            widgets.HBox([self.object_color, self.object_shape, self.container_color, self.container_shape]),
            widgets.HBox([self.distractors, self.seed, self.actor, self.run_button]),
            widgets.HBox([self.progress, self.status]),
            self.message,
        ])
        controls.add_class("labkit-controls")
        return controls

    def _wire_observers(self) -> None:
        """The text and the dropdowns keep each other in step; Run runs."""
        self.text.observe(lambda change: self._text_changed(), names="value")
        for dropdown in (self.object_color, self.object_shape, self.container_color, self.container_shape):
            dropdown.observe(lambda change: self._dropdown_changed(), names="value")
        self.run_button.on_click(lambda button: self._run_clicked())

    # ------------------------------------------------------------------ the instruction

    @property
    def error(self) -> str | None:
        """Why the instruction in the box cannot be run, or None when it is valid."""
        try:
            parse_instruction(self.text.value)
        except InstructionError as problem:
            return str(problem)
        return None

    def _text_changed(self) -> None:
        problem = self.error
        self.message.value = "" if problem is None else _error_html(problem)
        if problem is None and not self._syncing:
            parsed = parse_instruction(self.text.value)
            self._syncing = True
            try:
                self.object_color.value, self.object_shape.value = parsed.pick
                self.container_color.value, self.container_shape.value = parsed.place
            finally:
                self._syncing = False

    def _dropdown_changed(self) -> None:
        if self._syncing:
            return
        self._syncing = True
        try:
            self.text.value = format_instruction((self.object_color.value, self.object_shape.value),
                                                 (self.container_color.value, self.container_shape.value))
        finally:
            self._syncing = False

    # ------------------------------------------------------------------ running

    def _env_for(self, image_size: tuple[int, int]) -> PutInEnv:
        """The panel's simulator for the chosen distractors and image size (rebuilt when they change)."""
        n = int(self.distractors.value)  # the box holds 0 to MAX_DISTRACTORS
        if n != self.task.n_distractors:
            self.task = replace(self.task, n_distractors=n)
        if self.env is None or self.env.task != self.task or self.env.image_size != tuple(image_size):
            if self.env is not None:
                self.env.close()
            self.env = PutInEnv(task=self.task, image_size=tuple(image_size))
        return self.env

    def _acting(self) -> tuple[Callable[[list[dict[str, np.ndarray]], str], dict[str, Any]], PutInEnv, int | None]:
        """The act function of who acts, the env it acts in, and its action cap (None: the env's budget)."""
        if self.actor.value == POLICY:
            size = tuple(getattr(getattr(self.policy, "config", None), "observation_size", self.image_size))
            return self.policy.act, self._env_for(size), None
        env = self._env_for(self.image_size)
        oracle = Oracle(env, seed=int(self.seed.value))  # its noise from the seed, as in run_episode
        return (lambda history, instruction: oracle.act(history[-1])), env, ACTIONS_PER_EPISODE

    def run(self, instruction: str | None = None) -> Rollout | None:
        """Roll one episode out for the instruction in the box (or ``instruction``, typed in first).

        Returns the :class:`Rollout` (also in ``last_rollout`` and shown in ``replay``), or None when
        the instruction is invalid: then the panel shows why (``error`` holds the same message).
        """
        if instruction is not None:
            self.text.value = instruction
        problem = self.error
        if problem is not None:
            self.message.value = _error_html(problem)
            return None
        self.message.value = ""
        act, env, max_actions = self._acting()
        budget = max_actions or env.action_budget
        self.progress.max, self.progress.value, self.progress.bar_style = budget, 0, ""
        self.status.value = f"rolling out: at most {budget} actions…"

        def act_and_count(history: list[dict[str, np.ndarray]], text: str) -> dict[str, Any]:
            action = act(history, text)
            self.progress.value = len(history)
            self.status.value = f"rolling out: action {len(history)} of at most {budget}…"
            return action

        self.run_button.disabled = True
        try:
            result = roll_out(env, act_and_count, int(self.seed.value),
                              options={"instruction": self.text.value},  # the policy reads the words as typed
                              max_actions=max_actions)
        finally:
            self.run_button.disabled = False
        self.progress.bar_style = "success" if result.success else "danger"
        self.status.value = html.escape(f"done: {viz.rollout_outcome(result)} after {len(result.actions)} action(s)")
        self.last_rollout = result
        if self.replay is None:
            self.replay = RolloutReplay(result)
            self.children = (*self.children, self.replay)
        else:
            self.replay.rollout = result
        return result

    def _run_clicked(self) -> None:
        """The Run button: like :meth:`run`, but any error lands in the panel, never as a traceback."""
        try:
            self.run()
        except Exception as error:  # a click has no cell to show a traceback in
            self.message.value = _error_html(f"the run failed: {error.__class__.__name__}: {error}")
            self.status.value = "failed"

    def close(self) -> None:
        """Close the simulator and the widgets (ipywidgets also calls this when the panel is deleted)."""
        if getattr(self, "env", None) is not None:  # getattr: a panel whose __init__ failed has none
            self.env.close()
            self.env = None
        if getattr(self, "replay", None) is not None:
            self.replay.close()
        super().close()

    # ------------------------------------------------------------------ display

    def summary(self) -> str:
        """One line that says what Run would do now (the same on every run of the notebook)."""
        who = "the oracle" if self.actor.value == ORACLE else f"policy {_policy_name(self.policy)!r}"
        n = self.distractors.value
        line = (f"InstructionPanel: {self.text.value!r}, {who} acts, {n} distractor{'s' if n != 1 else ''}, "
                f"seed {self.seed.value}")
        if self.last_rollout is not None:
            line += f"; last run: {viz.rollout_outcome(self.last_rollout)}"
        return line

    def __repr__(self) -> str:
        return self.summary()

    def _repr_mimebundle_(self, **kwargs: Any) -> dict[str, Any]:
        return _bundle_with_fallback(super()._repr_mimebundle_(**kwargs), self.summary(), self.last_rollout)
