"""The instruction panel and the rollout replay, driven without a browser, as a student would.

Setting a widget's ``value`` (or calling a button's ``click()``) runs the same kernel-side code a
browser event runs; tests/test_browser.py checks the browser half.
"""

import base64
import dataclasses
import io
import shutil

import numpy as np
import pytest
from PIL import Image

import labkit
from labkit import viz
from labkit.tasks import Task
from labkit.widgets import DEFAULT_INSTRUCTION, InstructionPanel, RolloutReplay, save_animation

#: Small renders and one distractor keep each oracle episode near a tenth of a second.
SMALL_IMAGES = (64, 128)
RED_BLOCK = "put the red block into the green bowl"
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"


@pytest.fixture
def panel():
    p = InstructionPanel(image_size=SMALL_IMAGES, n_distractors=1, seed=0)
    yield p
    p.close()


@pytest.fixture(scope="module")
def oracle_rollout():
    p = InstructionPanel(image_size=SMALL_IMAGES, n_distractors=1, seed=0)
    rollout = p.run()
    p.close()
    return rollout


@pytest.fixture
def replay(oracle_rollout):
    return RolloutReplay(oracle_rollout)


def png_size(data: bytes) -> tuple[int, int]:
    return Image.open(io.BytesIO(data)).size


# --------------------------------------------------------------------------- the panel


def test_panel_starts_on_a_valid_instruction_with_dropdowns_that_match(panel):
    assert panel.text.value == DEFAULT_INSTRUCTION and panel.error is None
    assert (panel.object_color.value, panel.object_shape.value) == ("cyan", "star")
    assert (panel.container_color.value, panel.container_shape.value) == ("pink", "pan")
    assert [value for _, value in panel.actor.options] == ["oracle"]  # no policy given
    assert panel.replay is None


def test_choosing_dropdowns_fills_the_text_box(panel):
    panel.object_color.value = "red"
    panel.object_shape.value = "L-shaped block"
    panel.container_color.value = "green"
    panel.container_shape.value = "bowl"
    assert panel.text.value == "put the red L-shaped block into the green bowl"
    assert panel.error is None and panel.message.value == ""


def test_typing_a_valid_instruction_sets_the_dropdowns(panel):
    panel.text.value = "  Put the purple flower into the white pallet. "
    assert panel.error is None
    assert (panel.object_color.value, panel.object_shape.value) == ("purple", "flower")
    assert (panel.container_color.value, panel.container_shape.value) == ("white", "pallet")


def test_invalid_instruction_shows_its_error_in_the_panel_and_runs_nothing(panel):
    panel.text.value = "put the cyna star into the pink pan"
    assert "Did you mean" in panel.error and "cyan" in panel.error
    assert "cyan" in panel.message.value and "Traceback" not in panel.message.value
    panel.run_button.click()  # the button never raises: the message stays, nothing runs
    assert panel.last_rollout is None and panel.replay is None
    assert "Did you mean" in panel.message.value
    assert panel.run("take the star") is None
    assert "template" in panel.message.value
    assert panel.object_color.value == "cyan"  # dropdowns keep the last valid instruction


def test_clicking_run_rolls_the_oracle_out_and_shows_the_replay(panel):
    seen = []
    panel.progress.observe(lambda change: seen.append(change["new"]), names="value")
    panel.text.value = RED_BLOCK
    panel.run_button.click()
    rollout = panel.last_rollout
    assert rollout is not None and rollout.success, panel.message.value
    assert rollout.instruction == RED_BLOCK and rollout.seed == 0
    assert len(rollout.actions) == 4 and rollout.observations[0]["rgb_top"].shape == (*SMALL_IMAGES, 3)
    assert seen == [1, 2, 3, 4] and panel.progress.max == 4  # the bar moved during the rollout
    assert "success" in panel.status.value and not panel.run_button.disabled
    assert panel.replay in panel.children and panel.replay.rollout is rollout
    assert "success" in panel.replay.banner.value and RED_BLOCK in panel.replay.banner.value


def test_a_second_run_replays_in_the_same_replay(panel):
    first = panel.run()
    replay = panel.replay
    panel.seed.value = 1
    second = panel.run(RED_BLOCK)
    assert panel.replay is replay and replay.rollout is second and panel.children.count(replay) == 1
    assert not np.array_equal(first.observations[0]["rgb_top"], second.observations[0]["rgb_top"])


def test_distractors_and_seed_set_the_scene(panel):
    panel.distractors.value = 3
    panel.seed.value = 7
    rollout = panel.run()
    assert len(panel.env.items) == 2 + 3 and rollout.seed == 7
    assert panel.env.task == panel.task == Task(3)  # the box's count, made a Task once
    other = InstructionPanel(image_size=SMALL_IMAGES, n_distractors=3, seed=7)
    again = other.run()
    other.close()
    assert np.array_equal(rollout.observations[-1]["rgb_front"], again.observations[-1]["rgb_front"])


class ScriptedPolicy:
    """Stands in for a trained Policy: it has a config with an image size and an ``act``."""

    config = type("Config", (), {"name": "scripted", "observation_size": (32, 64)})()

    def __init__(self):
        self.calls = []

    def act(self, history, instruction):
        self.calls.append((len(history), instruction))
        return {"pos": np.array([0.5, 0.0, 0.3], np.float32), "rot": np.array([1, 0, 0, 0], np.float32),
                "release": 0}


def test_a_loaded_policy_acts_at_its_own_image_size_until_the_budget():
    policy = ScriptedPolicy()
    panel = InstructionPanel(policy, image_size=SMALL_IMAGES)
    assert panel.actor.value == "policy" and "scripted" in panel.actor.options[1][0]
    rollout = panel.run(RED_BLOCK)
    assert not rollout.success and len(rollout.actions) == panel.env.action_budget
    assert [c[0] for c in policy.calls] == list(range(1, panel.env.action_budget + 1))
    assert policy.calls[0][1] == RED_BLOCK
    assert rollout.observations[0]["rgb_top"].shape == (32, 64, 3)
    assert "failure" in panel.replay.banner.value and "not in the container" in panel.replay.banner.value
    panel.actor.value = "oracle"
    assert panel.run(RED_BLOCK).observations[0]["rgb_top"].shape == (*SMALL_IMAGES, 3)
    panel.close()


def test_the_panel_takes_other_wordings_and_the_policy_reads_them_as_typed():
    policy = ScriptedPolicy()
    panel = InstructionPanel(policy, image_size=SMALL_IMAGES)
    typed = "Pick up the red block and drop it in the green bowl"
    rollout = panel.run(typed)
    assert panel.error is None and rollout.instruction == typed
    assert {c[1] for c in policy.calls} == {typed}
    assert (panel.object_color.value, panel.object_shape.value) == ("red", "block")
    panel.text.value = "shove the red block into the green bowl"
    assert "Did you mean 'move'?" in panel.error and panel.run() is None
    panel.close()


def test_bad_panel_arguments_say_what_is_valid(tmp_path):
    with pytest.raises(ValueError, match="actor must be one of"):
        InstructionPanel(actor="policy")
    with pytest.raises(TypeError, match="act\\(history, instruction\\)"):
        InstructionPanel(policy=42)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        InstructionPanel(policy=tmp_path / "missing.pt")
    with pytest.raises(labkit.InstructionError, match="template"):
        InstructionPanel(instruction="hello")
    with pytest.raises(ValueError, match="n_distractors must be an integer from 0 to 4"):
        InstructionPanel(n_distractors=9)
    with pytest.raises(ValueError, match="n_distractors must be an integer from 0 to 4 .a panel's box holds one count"):
        InstructionPanel(n_distractors=(0, 4))  # a Task takes a range; the panel's box does not
    with pytest.raises(ValueError, match="seed must be an integer from 0"):
        InstructionPanel(seed=-1)


def test_an_error_during_a_click_lands_in_the_panel():
    class BrokenPolicy(ScriptedPolicy):
        def act(self, history, instruction):
            raise RuntimeError("the network is not trained")

    panel = InstructionPanel(BrokenPolicy(), image_size=SMALL_IMAGES)
    panel.run_button.click()
    assert "RuntimeError: the network is not trained" in panel.message.value
    assert not panel.run_button.disabled
    with pytest.raises(RuntimeError):  # called from code, the error is raised as usual
        panel.run()
    panel.close()


# --------------------------------------------------------------------------- the replay


def test_moving_the_slider_shows_that_step(replay, oracle_rollout):
    first_image = replay.image.value
    assert replay.slider.max == replay.play.max == 4 and replay.slider.value == 0
    assert "action 1 of 4" in replay.step_info.value and "empty [1, 0]" in replay.step_info.value
    replay.slider.value = 2
    assert replay.image.value != first_image and replay.image.value == replay.frame_png(2)
    assert "holding the cyan star [0, 1]" in replay.step_info.value
    assert "action 3 of 4" in replay.step_info.value
    assert labkit.oracle.describe_action(oracle_rollout.actions[2]) in replay.step_info.value
    replay.slider.value = 4
    assert "episode over: success" in replay.step_info.value
    # both views side by side, enlarged twice (64 px renders are shown 128 px tall)
    assert png_size(replay.image.value) == (2 * (2 * SMALL_IMAGES[1] + viz.VIEW_GAP_PX), 2 * SMALL_IMAGES[0])


def test_mask_overlay_toggle_changes_the_picture(replay):
    plain = replay.image.value
    replay.mask_overlay.value = True
    assert replay.image.value != plain and replay.image.value == replay.frame_png(0, mask_overlay=True)
    replay.mask_overlay.value = False
    assert replay.image.value == plain


def test_failure_banner_names_why(oracle_rollout):
    failed = dataclasses.replace(oracle_rollout, success=False, failure="the red block left the table")
    replay = RolloutReplay(failed)
    assert "failure: the red block left the table" in replay.banner.value and "✘" in replay.banner.value
    assert "failure" in replay.summary()


def test_saving_a_gif_from_code_and_from_the_button(replay, tmp_path):
    path = replay.save(tmp_path / "replay.gif")
    gif = Image.open(path)
    assert gif.format == "GIF" and gif.n_frames == 5
    assert gif.size[0] == png_size(replay.frame_png(0))[0]  # frames are the replay's, with a caption band
    replay.save_path.value = str(tmp_path / "button.gif")
    replay.mask_overlay.value = True
    replay.save_button.click()
    assert (tmp_path / "button.gif").exists() and "saved" in replay.save_message.value
    first = np.asarray(Image.open(tmp_path / "button.gif").convert("RGB"))
    assert not np.array_equal(first, np.asarray(Image.open(path).convert("RGB")))  # the overlay is in it


def test_saving_to_an_unknown_extension_says_what_is_valid(replay, tmp_path):
    with pytest.raises(ValueError, match=r"\.gif.*\.mp4"):
        replay.save(tmp_path / "replay.avi")
    replay.save_path.value = str(tmp_path / "replay")
    replay.save_button.click()
    assert ".gif" in replay.save_message.value and "Traceback" not in replay.save_message.value
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_mp4_without_ffmpeg_names_what_to_install(replay, tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="apt-get install ffmpeg"):
        replay.save(tmp_path / "replay.mp4")
    assert not (tmp_path / "replay.mp4").exists()


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ffmpeg is not installed (apt-get install ffmpeg)")
def test_mp4_with_ffmpeg(replay, tmp_path):
    data = replay.save(tmp_path / "replay.mp4").read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 1000


def test_a_rollout_loaded_from_disk_replays_the_same(oracle_rollout, tmp_path):
    path = oracle_rollout.save(tmp_path / "episode.npz")
    replay = RolloutReplay(path)
    assert replay.summary() == RolloutReplay(oracle_rollout).summary()
    replay.slider.value = 2
    assert replay.image.value == RolloutReplay(oracle_rollout).frame_png(2)
    assert "holding the cyan star" in replay.step_info.value
    other = dataclasses.replace(oracle_rollout, instruction=RED_BLOCK)
    replay.rollout = other
    assert replay.slider.value == 0 and RED_BLOCK in replay.banner.value


def test_bad_rollouts_get_clear_errors(oracle_rollout, tmp_path):
    empty = dataclasses.replace(oracle_rollout, observations=[], actions=[])
    with pytest.raises(ValueError, match="no observations"):
        RolloutReplay(empty)
    with pytest.raises(ValueError, match="no observations"):
        save_animation(empty, tmp_path / "empty.gif")
    with pytest.raises(ValueError, match="no observations"):
        empty.save(tmp_path / "empty.npz")
    with pytest.raises(ValueError, match="one action between each two observations"):
        RolloutReplay(dataclasses.replace(oracle_rollout, actions=oracle_rollout.actions[:2]))
    with pytest.raises(TypeError, match="Rollout"):
        RolloutReplay(42)
    with pytest.raises(ValueError, match="milliseconds"):
        RolloutReplay(oracle_rollout, frame_duration_ms=0)
    (tmp_path / "junk.npz").write_bytes(b"not a rollout")
    with pytest.raises(ValueError, match="not a readable labkit rollout"):
        RolloutReplay(tmp_path / "junk.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["junk.npz"]


# --------------------------------------------------------------------------- display in a notebook


def test_display_holds_the_widget_a_film_strip_and_a_stable_summary(replay, oracle_rollout):
    bundle = replay._repr_mimebundle_()
    assert bundle[WIDGET_VIEW]["model_id"] == replay.model_id
    assert bundle["text/plain"] == ("RolloutReplay of 'put the cyan star into the pink pan' (seed 0): "
                                    "success after 4 action(s), 5 frames")
    strip = Image.open(io.BytesIO(base64.b64decode(bundle["image/png"])))
    assert strip.format == "PNG" and strip.size[0] > strip.size[1]  # five frames in a row
    again = RolloutReplay(oracle_rollout)._repr_mimebundle_()
    assert again["text/plain"] == bundle["text/plain"] and again[WIDGET_VIEW] != bundle[WIDGET_VIEW]


def test_panel_display_summary_says_what_run_would_do(panel):
    bundle = panel._repr_mimebundle_()
    assert WIDGET_VIEW in bundle and "image/png" not in bundle  # nothing rolled out yet
    assert bundle["text/plain"] == ("InstructionPanel: 'put the cyan star into the pink pan', "
                                    "the oracle acts, 1 distractor, seed 0")
    panel.run()
    bundle = panel._repr_mimebundle_()
    assert bundle["text/plain"].endswith("; last run: success") and "image/png" in bundle


def test_replay_frame_and_overlay_check_their_arguments(oracle_rollout):
    obs = oracle_rollout.observations[0]
    with pytest.raises(ValueError, match="scale"):
        viz.replay_frame(obs, scale=0)
    with pytest.raises(ValueError, match="alpha"):
        viz.overlay_mask(obs["rgb_top"], obs["seg_top"], alpha=2.0)
    captioned = viz.replay_frame(obs, caption="step 0/4")
    assert captioned.shape[0] == SMALL_IMAGES[0] + viz.CAPTION_BAND_PX and captioned.dtype == np.uint8
    overlay = viz.overlay_mask(obs["rgb_top"], obs["seg_top"])
    background = obs["seg_top"] == labkit.catalog.BACKGROUND_ID
    inner = background & ~viz.mask_edges(obs["seg_top"])
    assert (overlay[inner] <= obs["rgb_top"][inner]).all()  # the background is dimmed, never brightened


def test_widgets_are_exported_at_the_top():
    assert labkit.InstructionPanel is InstructionPanel and labkit.RolloutReplay is RolloutReplay
