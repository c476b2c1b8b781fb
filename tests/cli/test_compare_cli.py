"""``rectify eval`` writes outcomes.npz (metrics.json derived from it) and ``rectify compare`` reads it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rectify.cli.main import main


@pytest.fixture(scope="module")
def eval_dir(tiny_dataset_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    rc = main(["eval", "--data", str(tiny_dataset_path), "--predictor", "constant-velocity", "lane-following",
               "--eval-h-steps", "6,2", "--k", "2", "--num-scenarios", "4", "--batch-size", "3",
               "--panels", "0", "--no-progress", "--out", str(out)])
    assert rc == 0
    return out


def test_outcomes_npz_holds_every_model_h_step_and_scenario(eval_dir):
    with np.load(eval_dir / "outcomes.npz", allow_pickle=False) as z:
        assert z["models"].tolist() == ["constant-velocity", "lane-following"]
        assert z["h_steps"].tolist() == ["6.0", "2.0"]
        assert z["scenario_index"].tolist() == [0, 1, 2, 3]
        assert z["scenario_id"].shape == (4,)
        assert int(z["k"]) == 2
        for name in ("collided", "collision_type", "offroad", "ADE_1", "FDE_1", "miss_1", "minADE_k",
                     "minFDE_k", "miss_k"):
            assert z[name].shape == (2, 2, 4), name
        assert ((z["collision_type"] > 0) == z["collided"]).all()


def test_metrics_json_is_derived_from_outcomes_and_equals_evaluate(eval_dir, tiny_dataset_path):
    from rectify.eval.evaluate import EvalConfig, evaluate, make_baseline
    from rectify.scenarios import load_scenarios

    metrics = json.loads((eval_dir / "metrics.json").read_text())
    scenarios = load_scenarios(str(tiny_dataset_path))
    cfg = EvalConfig(eval_h_steps=(6.0, 2.0), k=2, num_scenarios=4, batch_size=3)
    for name in ("constant-velocity", "lane-following"):
        direct = evaluate(make_baseline(name, dt=scenarios.dt, num_modes=2), scenarios, cfg, progress=False)
        for h, values in direct.items():
            got = metrics[name][h]
            for key, value in values.items():
                if key in ("num_scenarios", "collision_pct", "offroad_rate", "MR_1", "MR_2"):
                    assert got[key] == value, (name, h, key)  # counts: identical
                else:
                    assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-12), (name, h, key)
                lo, hi = got[f"{key}_ci95"] if key != "num_scenarios" else (value, value)
                assert lo <= got[key] <= hi
            assert got["at_fault_collision_pct"] <= got["collision_pct"]
            assert sum(got["collision_types"].values()) * 100 / 4 == pytest.approx(got["collision_pct"])


def test_compare_from_the_command_line(eval_dir, tmp_path, capsys):
    out = tmp_path / "c.json"
    argv = ["compare", str(eval_dir), "--baseline", "constant-velocity", "--model", "lane-following",
            "--out", str(out), "--bootstrap", "200"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "| collision_pct | 6 s |" in text and "| collision_pct | 2 s |" in text
    doc = json.loads(out.read_text())
    assert doc["baseline_runs"] == ["constant-velocity"] and doc["num_scenarios"] == 4
    for h in ("6.0", "2.0"):
        r = doc["metrics"]["collision_pct"][h]
        assert set(r) >= {"reduction_pct", "ci95", "p_value", "test"}
        assert 0.0 <= r["p_value"] <= 1.0
    # never overwritten without --overwrite
    assert main(argv) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0


def test_self_comparison_gives_exactly_zero(eval_dir, tmp_path, capsys):
    out = tmp_path / "self.json"
    assert main(["compare", str(eval_dir), "--baseline", "lane-following", "--model", "lane-following",
                 "--metric", "ADE_1,FDE_1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    for metric in ("ADE_1", "FDE_1"):
        for r in doc["metrics"][metric].values():
            assert r["reduction_pct"] == 0.0 and r["ci95"] == [0.0, 0.0] and r["p_value"] == 1.0


@pytest.mark.parametrize("extra, message", [
    (["--baseline", "cv", "--model", "lane-following"], "available: constant-velocity, lane-following"),
    (["--baseline", "constant-velocity", "--model", "lane-following", "--metric", "nope"], "unknown --metric nope"),
])
def test_compare_errors_are_one_line(eval_dir, tmp_path, capsys, extra, message):
    assert main(["compare", str(eval_dir), "--out", str(tmp_path / "x.json"), *extra]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_compare_refuses_a_folder_without_outcomes(tmp_path, capsys):
    assert main(["compare", str(tmp_path), "--baseline", "a", "--model", "b"]) == 1
    assert "has neither outcomes.npz" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "missing"), "--baseline", "a", "--model", "b"]) == 1
    assert "is not a folder" in capsys.readouterr().err


def test_compare_reads_reproduces_per_model_outcome_files(eval_dir, tmp_path, capsys):
    """``rectify reproduce``'s OUT/eval holds one outcome file per model (``<stem>.npz``, reactive
    ones ``<stem>_reactive.npz``): compare merges them and finds what it finds in one file."""
    from rectify.eval.outcomes import Outcomes, write_outcomes

    whole = Outcomes.load(eval_dir / "outcomes.npz")

    def one_model(model, flip_collisions=False):
        per = {}
        for h in whole.h_steps:
            fields = {f: v[0] for f, v in whole.get(model, h).items()}
            if flip_collisions:
                fields["collided"] = ~fields["collided"].astype(bool)
            per[h] = {**fields, "index": whole.scenario_index}
        return {model: per}

    cache = tmp_path / "eval"
    cache.mkdir()
    for model in ("constant-velocity", "lane-following"):
        write_outcomes(cache / f"{model}.npz", one_model(model), k=whole.k, scenario_ids=whole.scenario_id.tolist())
    # a reactive file beside them is not mixed into the log comparison
    write_outcomes(cache / "lane-following_reactive.npz", one_model("lane-following", flip_collisions=True),
                   k=whole.k, scenario_ids=whole.scenario_id.tolist())
    argv = ["--baseline", "constant-velocity", "--model", "lane-following", "--bootstrap", "200"]
    assert main(["compare", str(eval_dir), "--out", str(tmp_path / "one.json"), *argv]) == 0
    assert main(["compare", str(cache), "--out", str(tmp_path / "merged.json"), *argv]) == 0
    one, merged = (json.loads((tmp_path / f).read_text()) for f in ("one.json", "merged.json"))
    assert merged["metrics"] == one["metrics"] and merged["agents"] == "log"
    # --agents reactive finds only the reactive file: constant velocity has none
    assert main(["compare", str(cache), "--agents", "reactive", "--out", str(tmp_path / "r.json"), *argv]) == 1
    assert "'constant-velocity' is not in" in capsys.readouterr().err
