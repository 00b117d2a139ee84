"""The generalization experiment and the command-line options of the robustness stage."""

import json
from pathlib import Path

import pytest

from labkit.__main__ import main
from labkit.generalization import ROW_NAMES, ROWS, format_results, get_row, load_results, run_generalization

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "ours.pt"


def test_rows_ask_what_the_issue_asks():
    names = {row.name: row for row in ROWS}
    assert names["four_distractors"].n_distractors == 4
    assert names["lookalikes"].distractor_sampler == "lookalike"
    assert names["held_out_wordings"].wording == "held-out"
    assert names["unseen_pairs"].split == "pairs-test" and names["unseen_pairs"].training == "pairs"
    assert names["unseen_items"].split == "items-test" and names["unseen_items"].training == "items"
    assert names["table2_episodes"].seed == 2_000_000
    with pytest.raises(ValueError, match="unknown generalization row 'bogus'; valid: one_distractor"):
        get_row("bogus")


def test_tiny_run_writes_rows_resumes_and_ships(tmp_path):
    kwargs = dict(data=tmp_path / "data", results=tmp_path / "results", runs=tmp_path / "runs", n_demos=2,
                  test_episodes=2, rows=("one_distractor", "lookalikes", "unseen_pairs"), workers=1,
                  baseline=SHIPPED, checkpoint=tmp_path / "ours.pt", epochs=1, eval_every=1, eval_episodes=1)
    table = run_generalization(**kwargs)
    assert set(table["rows"]) == {"one_distractor", "lookalikes", "unseen_pairs"}
    assert set(table["trainings"]) == {"robust", "pairs"}
    assert table["trainings"]["pairs"]["split"] == "pairs-train"
    lookalikes = table["rows"]["lookalikes"]
    assert lookalikes["task"] == {"n_distractors": 3, "distractor_sampler": "lookalike", "wording": "template",
                                  "split": "all"}
    assert lookalikes["episodes"] == 2 and len(lookalikes["failures"]) == 2 - lookalikes["successes"]
    assert table["rows"]["unseen_pairs"]["task"]["split"] == "pairs-test"
    assert set(table["baseline"]) == {"checkpoint", "one_distractor", "lookalikes"}  # not the split rows
    assert (tmp_path / "ours.pt").exists()
    stored = load_results(tmp_path / "results" / "generalization.json")
    assert stored == json.loads(json.dumps(table))
    mtime = (tmp_path / "results" / "generalization.json").stat().st_mtime_ns
    run_generalization(**kwargs)  # everything done already: nothing retested, nothing rewritten
    assert (tmp_path / "results" / "generalization.json").stat().st_mtime_ns == mtime
    text = format_results(stored)
    assert "| 3 look-alike distractors | every pair |" in text and "| unseen object × container pairs | `pairs-train` |" in text
    assert "≥ 90%" in text


def test_missing_and_foreign_results(tmp_path):
    with pytest.raises(FileNotFoundError, match="python -m labkit experiment generalization"):
        load_results(tmp_path / "none.json")
    (tmp_path / "t.json").write_text(json.dumps({"format": 1, "rows": {}}))
    with pytest.raises(ValueError, match="not a labkit generalization results file"):
        load_results(tmp_path / "t.json")


def test_evaluate_command_takes_the_task_options_and_records_them(tmp_path, capsys):
    out = tmp_path / "result.json"
    assert main(["evaluate", "--checkpoint", str(SHIPPED), "--episodes", "2", "--seed", "77", "--distractors", "4",
                 "--lookalikes", "--wording", "held-out", "--json", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("success_rate: ")
    result = json.loads(out.read_text())
    assert {k: result[k] for k in ("n_distractors", "distractor_sampler", "wording", "split", "episodes")} == {
        "n_distractors": 4, "distractor_sampler": "lookalike", "wording": "held-out", "split": "all", "episodes": 2}


@pytest.mark.parametrize("argv, says", [
    (["--distractors", "5"], "integer from 0 to 4"),
    (["--wording", "paraphrase"], "wording must be one of template, seen, held-out, or a sentence"),
    (["--wording", "shift the {pick} over to the {place}"], "does not follow the template"),
    (["--distractors", "0-4"], "invalid int value"),  # a range is for collecting; a test row has one count
    (["--split", "everything"], "invalid choice: 'everything'"),
])
def test_evaluate_command_refuses_bad_task_options(argv, says, capsys):
    try:
        code = main(["evaluate", "--checkpoint", str(SHIPPED), "--episodes", "1", *argv])
    except SystemExit as stop:  # argparse's own refusals
        code = stop.code
    assert code == 2 and says in capsys.readouterr().err


def test_collect_command_takes_ranges_lookalikes_wordings_and_splits(tmp_path, capsys):
    folder = tmp_path / "d"
    assert main(["collect", "--n", "2", "--out", str(folder), "--image-size", "32x64", "--distractors", "0-4",
                 "--distractor-sampler", "mixed", "--wording", "seen", "--split", "items-train"]) == 0
    settings = json.loads((folder / "meta.json").read_text())["settings"]
    assert (settings["n_distractors"], settings["distractor_sampler"], settings["wording"], settings["split"]) == (
        [0, 4], "mixed", "seen", "items-train")
    with pytest.raises(SystemExit):
        main(["collect", "--n", "2", "--out", str(tmp_path / "e"), "--distractors", "4-"])
    assert "a count N or a range LOW-HIGH" in capsys.readouterr().err
    assert main(["collect", "--n", "2", "--out", str(tmp_path / "f"), "--distractors", "3-1"]) == 2
    assert "or a range (low, high)" in capsys.readouterr().err


def test_experiment_command_refuses_an_unknown_row(capsys):
    assert main(["experiment", "generalization", "--rows", "one_distractor,bogus"]) == 2
    assert "unknown generalization row 'bogus'" in capsys.readouterr().err
    assert set(ROW_NAMES) >= {"one_distractor", "unseen_items"}
