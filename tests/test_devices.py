"""``--device auto|cpu|cuda|mps``: labkit.devices.resolve_device and the precision each device trains at.

The GPUs are mocked (torch.cuda.is_available, torch.backends.mps.is_available), so every case runs
on any machine in seconds.
"""

from pathlib import Path

import pytest
import torch

import labkit.training as training
from labkit.__main__ import main
from labkit.devices import AUTO_PICKS, available_devices, describe, resolve_device
from labkit.training import RECIPES, autocast_dtype, needs_grad_scaler
from interruptions import crash_after_first_save  # tests/interruptions.py

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "ours.pt"


def machine(monkeypatch, cuda: int = 0, mps: bool = False, cuda_bf16: bool = True) -> None:
    """Pretend this machine has ``cuda`` CUDA GPUs and (or) Apple MPS."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: cuda)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: cuda_bf16)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: mps)


@pytest.mark.parametrize("cuda, mps, picked", [(1, True, "cuda"), (2, False, "cuda"), (0, True, "mps"),
                                               (0, False, "cpu")])
def test_auto_picks_cuda_then_mps_then_the_cpu(monkeypatch, cuda, mps, picked):
    machine(monkeypatch, cuda=cuda, mps=mps)
    assert resolve_device("auto") == resolve_device(None) == resolve_device() == torch.device(picked)
    assert resolve_device(" AUTO ").type == picked


def test_explicit_names(monkeypatch):
    machine(monkeypatch, cuda=2, mps=True)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("cuda") == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("mps") == torch.device("mps")
    assert resolve_device(torch.device("cuda", 0)) == torch.device("cuda", 0)
    assert available_devices() == ["cpu", "cuda:0", "cuda:1", "mps"]


@pytest.mark.parametrize("name, says", [
    ("cuda", "device 'cuda' is not available: no CUDA GPU is available; this machine has: cpu"),
    ("cuda:0", "no CUDA GPU is available"),
    ("mps", "device 'mps' is not available: Apple MPS is not available; this machine has: cpu"),
    ("nonsense", "unknown device 'nonsense'; valid: auto, cpu, cuda, mps (or cuda:N); this machine has: cpu"),
    ("xla", "unknown device 'xla'"),
    ("", "unknown device ''"),
])
def test_an_unknown_or_absent_device_is_a_clear_error(monkeypatch, name, says):
    machine(monkeypatch)
    with pytest.raises(ValueError) as error:
        resolve_device(name)
    assert says in str(error.value)


def test_a_gpu_index_past_the_last_is_an_error(monkeypatch):
    machine(monkeypatch, cuda=2)
    with pytest.raises(ValueError, match=r"'cuda:2' is not available: there are 2 CUDA GPU\(s\); this machine "
                                         r"has: cpu, cuda:0, cuda:1"):
        resolve_device("cuda:2")


def test_the_autocast_dtype_of_each_device(monkeypatch):
    monkeypatch.delenv(training.PRECISION_ENV, raising=False)
    recipe = RECIPES["fast"]
    cpu, cuda, mps = torch.device("cpu"), torch.device("cuda"), torch.device("mps")
    monkeypatch.setattr(training, "bf16_available", lambda device: True)
    assert autocast_dtype(recipe, cpu) is torch.bfloat16  # AMX / AVX-512-BF16
    monkeypatch.setattr(training, "bf16_available", lambda device: False)
    assert autocast_dtype(recipe, cpu) is None  # fp32
    machine(monkeypatch, cuda=1, cuda_bf16=True)
    assert autocast_dtype(recipe, cuda) is torch.bfloat16
    machine(monkeypatch, cuda=1, cuda_bf16=False)
    assert autocast_dtype(recipe, cuda) is torch.float16  # an older GPU: fp16, with a GradScaler
    assert autocast_dtype(recipe, mps) is torch.float16
    assert [needs_grad_scaler(d) for d in (None, torch.bfloat16, torch.float16)] == [False, False, True]
    assert training.uses_bf16(recipe, cpu) is False


@pytest.mark.parametrize("asked, dtype", [("fp32", None), ("bf16", torch.bfloat16)])
def test_labkit_precision_forces_every_device(monkeypatch, asked, dtype):
    machine(monkeypatch, cuda=1, cuda_bf16=False)
    monkeypatch.setattr(training, "bf16_available", lambda device: asked == "fp32")  # the opposite of asked
    monkeypatch.setenv(training.PRECISION_ENV, asked)
    for device in ("cpu", "cuda", "mps"):
        assert autocast_dtype(RECIPES["fast"], torch.device(device)) is dtype, device


def test_describe_says_device_and_precision():
    assert describe(torch.device("cpu"), torch.bfloat16) == "cpu (bf16 autocast)"
    assert describe(torch.device("cuda", 0), torch.float16) == "cuda:0 (fp16 autocast, gradient scaling)"
    assert describe(torch.device("mps"), None) == "mps (fp32)"


@pytest.mark.parametrize("command", ["train", "evaluate", "experiment"])
def test_help_names_auto_and_what_it_picks(command, capsys):
    with pytest.raises(SystemExit) as stop:
        main([command, "--help"])
    assert stop.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())  # argparse wraps the help text
    assert "--device auto|cpu|cuda|mps" in shown
    assert AUTO_PICKS in shown and "auto: CUDA if available, else Apple MPS, else the CPU" in shown


@pytest.mark.parametrize("argv", [
    ["train", "--data", "d", "--config", "ours", "--out", "o"],
    ["evaluate", "--checkpoint", "c.pt"],
    ["experiment", "table2"],
])
def test_an_unknown_device_exits_2_with_a_message(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--device", "nonsense"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "argument --device: unknown device 'nonsense'; valid: auto, cpu, cuda, mps" in err


def test_an_absent_device_exits_2_with_what_the_machine_has(monkeypatch, capsys):
    machine(monkeypatch)
    with pytest.raises(SystemExit) as stop:
        main(["evaluate", "--checkpoint", "c.pt", "--device", "cuda"])
    assert stop.value.code == 2 and "this machine has: cpu" in capsys.readouterr().err


def test_evaluate_says_its_device_on_stderr(capsys):
    assert main(["evaluate", "--checkpoint", str(SHIPPED), "--episodes", "1", "--device", "cpu"]) == 0
    out, err = capsys.readouterr()
    assert "device: cpu (fp32)" in err.splitlines() and "device" not in out  # stderr: notebooks' outputs stay
    assert out.strip().splitlines()[-1].startswith("success_rate: ")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from labkit.dataset import collect_demos

    folder = tmp_path_factory.mktemp("demos")
    collect_demos(folder, 2, seed=0, workers=1, image_size=(32, 64))
    return folder


def test_the_grad_scaler_steps_and_resumes_its_scale(demos, tmp_path, monkeypatch):
    """The fp16 path's GradScaler (CUDA/MPS), run on the CPU: scaled steps, a finite fit, the scale kept in last.pt.

    In fp32 (fp16 autocast on a CPU is several times slower, and a scaler's steps do not depend on
    the dtype): one step per epoch, two epochs, interrupted after the first.
    """
    monkeypatch.setenv(training.PRECISION_ENV, "fp32")
    monkeypatch.setattr(training, "needs_grad_scaler", lambda autocast: True)
    tiny = training.Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=8)  # 2 demos: 8 steps
    seen = []
    real_epoch = training._train_epoch

    def spying_epoch(*args, **kwargs):
        seen.append(args[11].is_enabled())  # the scaler
        return real_epoch(*args, **kwargs)

    monkeypatch.setattr(training, "_train_epoch", spying_epoch)
    with crash_after_first_save(monkeypatch):
        training.train("no_stacking", demos, recipe=tiny, out=tmp_path / "run", device="cpu")
    extra = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["extra"]
    assert extra["epoch"] == 1 and extra["scaler"]["scale"] == 2.0 ** 16  # no overflow: the first scale
    result = training.train("no_stacking", demos, recipe=tiny, out=tmp_path / "run", device="cpu")
    assert seen == [True, True]
    assert [h["epoch"] for h in result.history] == [1, 2] and result.history[1]["loss"] < result.history[0]["loss"]
    assert all(torch.isfinite(p).all() for p in result.policy.parameters())
