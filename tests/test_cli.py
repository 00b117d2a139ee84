"""The command line: ``python -m labkit rollout | bench | notebooks``."""

import subprocess
import sys

from labkit.__main__ import main


def test_rollout_runs_the_env_end_to_end(tmp_path, capsys):
    film = tmp_path / "film.png"
    code = main(["rollout", "--instruction", "put the cyan star into the pink pan", "--seed", "0",
                 "--image-size", "64x128", "--save", str(film)])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert out[0] == "instruction: put the cyan star into the pink pan"
    assert sum(line.startswith("action ") for line in out) == 4
    assert out[-1] == "success: True"
    assert film.stat().st_size > 1000


def test_rollout_bad_instruction_says_what_is_valid(capsys):
    assert main(["rollout", "--instruction", "put the cyan star into the pink pann"]) == 2
    assert "Did you mean 'pan'" in capsys.readouterr().err


def test_bench_prints_its_figures(capsys):
    assert main(["bench", "env", "--episodes", "1", "--image-size", "32x64"]) == 0
    out = capsys.readouterr().out
    for word in ("reset", "step", "render", "episode"):
        assert word in out


def test_unknown_command_lists_the_valid_ones(capsys):
    assert main(["fly"]) == 2
    valid = capsys.readouterr().out.splitlines()[-1]
    assert valid.startswith("unknown command 'fly'; valid:")
    assert all(name in valid for name in ("bench", "rollout", "notebooks"))


def test_module_entry_point_exit_code():
    done = subprocess.run([sys.executable, "-m", "labkit", "fly"], capture_output=True, text=True)
    assert done.returncode == 2 and "unknown command 'fly'" in done.stdout


def test_train_bench_reports_samples_and_share_of_peak(capsys):
    from labkit.bench import bench_train, print_train_bench

    rows = bench_train("no_stacking", recipes=("cpu",), steps=3)
    assert rows[0]["samples_per_s"] > 0 and 0 < rows[0]["share_of_peak"] < 1.5
    print_train_bench(rows, "no_stacking")
    assert "samples/s" in capsys.readouterr().out
