"""The Table 2 experiment: its bookkeeping on a tiny run, its errors, its table."""

import json

import pytest

from labkit.experiment import TABLE2_ROWS, format_table, load_table, results_path, run_table2


def test_bad_rows_and_recipes(tmp_path):
    with pytest.raises(ValueError, match="valid: ours"):
        run_table2(demos=tmp_path / "d", results=tmp_path / "r", rows=("ours", "oursss"))
    with pytest.raises(ValueError, match="unknown recipe"):
        run_table2(demos=tmp_path / "d", results=tmp_path / "r", recipe="gpu")


def test_missing_and_foreign_results(tmp_path):
    with pytest.raises(FileNotFoundError, match="experiment table2"):
        load_table(tmp_path / "table2.json")
    (tmp_path / "table2.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match="not a labkit Table 2"):
        load_table(tmp_path / "table2.json")
    assert results_path(tmp_path, "fast").name == "table2.json"  # the default recipe's
    assert results_path(tmp_path, "paper").name == "table2_paper.json"
    assert results_path(tmp_path, "cpu").name == "table2_cpu.json"


def test_tiny_run_writes_rows_resumes_and_ships(tmp_path):
    kwargs = dict(demos=tmp_path / "demos", results=tmp_path / "results", runs=tmp_path / "runs", epochs=1,
                  eval_every=1, eval_episodes=1, test_episodes=2, n_demos=3, rows=("no_stacking",),
                  checkpoint=tmp_path / "ours.pt")
    table = run_table2(**kwargs)
    row = table["rows"]["no_stacking"]
    assert row["test_episodes"] == 2 and 0 <= row["success_final"] <= 1
    assert row["success_history"] and row["epochs"] == 1 and row["wall_s"] > 0
    assert row["test_seeds"][0] >= 2_000_000 and len(row["failures"]) == 2 - row["test_successes"]
    stored = load_table(tmp_path / "results" / "table2.json")
    assert stored == json.loads(json.dumps(table))
    mtime = (tmp_path / "results" / "table2.json").stat().st_mtime_ns
    run_table2(**kwargs)  # a finished row with the same settings is kept, not retrained
    assert (tmp_path / "results" / "table2.json").stat().st_mtime_ns == mtime
    assert not (tmp_path / "ours.pt").exists()  # only the ours row ships a checkpoint
    text = format_table(stored)
    assert "| no_stacking | keypoints | — |" in text and set(TABLE2_ROWS) >= set(stored["rows"])
    paper_row = dict(stored["rows"]["no_stacking"], network="paper")
    assert "| paper_no_stacking | paper | 82.5% |" in format_table({"rows": {"paper_no_stacking": paper_row}})


def test_rows_of_another_config_are_retrained():
    """A row is kept only for the config it was trained with; fields it predates count as defaults."""
    import dataclasses

    from labkit.experiment import same_config
    from labkit.policy import get_config

    config = get_config("no_embedding", image_size=(64, 128))
    stored = json.loads(json.dumps(dataclasses.asdict(config)))
    assert same_config(stored, config)
    older = {k: v for k, v in stored.items() if k != "keypoint_xy"}  # written before the field existed
    assert same_config(older, config)
    assert not same_config(older, get_config("ours", image_size=(64, 128)))
    assert not same_config({**stored, "hidden": 128}, config)


def test_kept_failures_replace_a_rows_earlier_ones(tmp_path):
    from labkit.failures import keep_failures

    (tmp_path / "ours_seed7.npz").write_bytes(b"from an earlier run")
    (tmp_path / "no_stacking_seed7.npz").write_bytes(b"another row's")
    assert keep_failures([], tmp_path, "ours") == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_stacking_seed7.npz"]
