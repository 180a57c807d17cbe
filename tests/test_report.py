"""Table II's statistics and the paper's ordering check: the training run as the unit, on known
numbers, and the table rebuilt from the run units that table_ii.json keeps."""

import json
from pathlib import Path

import numpy as np
import pytest

from evaluation.report import (
    ReportConfig,
    Run,
    _paper_markdown,
    difference_interval,
    ordering,
    ordering_markdown,
    report,
    t_interval,
    table_ii,
    table_markdown,
    table_section,
    units_from_report,
    write_tables,
)


def cell(successes):
    return {"run_units": [{"success_rate": s} for s in successes]}


def test_t_interval_uses_students_t_for_the_units_given():
    mean, half = t_interval([70.0, 80.0, 90.0])
    assert mean == 80.0 and half == pytest.approx(4.303 * 10 / np.sqrt(3), rel=1e-4)
    nine = [60.0, 62.0, 64.0, 66.0, 68.0, 70.0, 72.0, 74.0, 76.0]
    assert t_interval(nine)[1] == pytest.approx(2.306 * np.std(nine, ddof=1) / 3, rel=1e-4)
    assert t_interval([50.0]) == (50.0, None), "one run: no interval, not a zero-width one"


def test_welchs_interval_on_a_difference():
    a, b = [80.0, 84.0, 76.0], [60.0, 70.0, 65.0, 66.0]
    diff, half = difference_interval(a, b)
    va, vb = np.var(a, ddof=1) / 3, np.var(b, ddof=1) / 4
    dof = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 3)
    assert int(dof) == 4 and diff == pytest.approx(80 - 65.25)
    assert half == pytest.approx(2.776 * np.sqrt(va + vb))
    assert difference_interval([98.0, 98.0], [98.0, 98.0]) == (0.0, 0.0)
    assert difference_interval([80.0, 84.0, 76.0], [73.3]) == (pytest.approx(6.7), None)


def run_tested(seed, successes, collisions, method="pta-rlhg", protocol="test", **fields):
    """A run with one test under ``protocol``: an evaluation seed of 50 episodes per rate."""
    per_seed = [
        {"episodes": 50, "success_rate": s / 50, "collision_rate": c / 50,
         "distance_mean": 50.0 + s, "distance_std": 2.0}
        for s, c in zip(successes, collisions, strict=True)
    ]  # fmt: skip
    pooled = {
        "episodes": 50 * len(per_seed),
        "success_rate": sum(successes) / (50 * len(per_seed)),
        "collision_rate": sum(collisions) / (50 * len(per_seed)),
        "distance_mean": float(np.mean([u["distance_mean"] for u in per_seed])),
        "distance_std": float(np.sqrt(4.0 + np.var([u["distance_mean"] for u in per_seed]))),
    }
    test = {"protocol": {"protocol": protocol, "blind_spot": "road_users"},
            "per_seed": per_seed, "pooled": pooled}  # fmt: skip
    return Run(Path(f"{method}-s{seed}"), "left_turn", method, seed, tests=[test], **fields)


def test_the_interval_runs_across_training_runs_not_their_evaluation_seeds():
    runs = [
        run_tested(0, [42, 42, 42], [3, 4, 3]),  # 84.0%: 126 of 150
        run_tested(1, [40, 41, 41], [6, 5, 6]),  # 81.3%
        run_tested(2, [35, 40, 40], [9, 8, 8]),  # 76.7%
        run_tested(3, [0, 0, 0], [50, 50, 50], protocol="validation"),  # not a test-protocol run
    ]
    cell = table_ii(runs)["pta-rlhg"]["left_turn"]
    rates = [100 * 126 / 150, 100 * 122 / 150, 100 * 115 / 150]
    assert cell["runs"] == 3 and cell["episodes"] == 450
    assert [u["success_rate"] for u in cell["run_units"]] == pytest.approx(rates)
    mean, half = cell["success_rate"]["mean"], cell["success_rate"]["ci95"]
    assert mean == pytest.approx(80.6667, abs=1e-4)
    assert half == pytest.approx(4.303 * np.std(rates, ddof=1) / np.sqrt(3), rel=1e-4)
    assert half == pytest.approx(9.22, abs=0.01), "the quick study's left-turn PTA-RLHG"
    nine = [100 * s / 50 for s in (42, 42, 42, 40, 41, 41, 35, 40, 40)]
    assert half > t_interval(nine)[1] * 2, "nine (run x seed) units would be much narrower"
    assert [u["collision_rate"] for u in cell["run_units"]] == pytest.approx(
        [100 * 10 / 150, 100 * 17 / 150, 100 * 25 / 150]
    )
    assert cell["distance_std"] > 2.0, "the spread of episodes, pooled across runs"
    validation = table_ii(runs, protocol="validation")["pta-rlhg"]["left_turn"]
    assert validation["runs"] == 1 and validation["success_rate"]["mean"] == 0.0


def test_a_method_with_one_run_says_so_in_the_table_and_the_ordering():
    runs = [run_tested(s, [42, 40, 41], [4, 5, 4]) for s in range(3)]
    runs.append(run_tested(0, [36, 37, 37], [10, 9, 9], method="tebc"))
    table = table_ii(runs)
    assert table["tebc"]["left_turn"]["success_rate"]["ci95"] is None
    row = next(r for r in table_markdown(table).splitlines() if r.startswith("| TEBC |"))
    assert "73.3 (n = 1 run)" in row and "±" not in row.split("|")[2]
    pair = next(p for p in ordering(table) if p["other"] == "tebc")
    assert pair["holds"] and not pair["beyond_noise"] and pair["ci95"] is None
    assert pair["runs"] == [3, 1]
    assert "PTA-RLHG - TEBC: +8.7, no interval (TEBC: n = 1 run)" in ordering_markdown([pair])


def test_the_ordering_names_what_holds_what_fails_and_what_is_noise():
    table = {
        "pta-rlhg": {"left_turn": cell([80, 82, 78]), "overtake": cell([98, 98, 98])},
        "hug-rl": {"left_turn": cell([90, 91, 89]), "overtake": cell([98, 98, 98])},
        "tebc": {"left_turn": cell([70, 80, 75]), "overtake": cell([98, 96, 100])},
        "td3": {"left_turn": cell([20, 30, 25])},
        "pta-rl": {"left_turn": cell([70, 72, 74])},
    }
    pairs = {(p["scenario"], p["claim"], p["method"], p["other"]): p for p in ordering(table)}
    top = "PTA-RLHG at or above every other method"
    hug = pairs[("left_turn", top, "pta-rlhg", "hug-rl")]
    assert not hug["holds"] and hug["beyond_noise"] and hug["difference"] == pytest.approx(-10)
    assert pairs[("overtake", top, "pta-rlhg", "hug-rl")]["holds"], "a tie is at or above"
    tie = pairs[("overtake", "pretrained guided above its BC start", "pta-rlhg", "tebc")]
    assert not tie["holds"] and not tie["beyond_noise"], "a tie is not above"
    start = pairs[("left_turn", "pretrained guided above its BC start", "pta-rlhg", "tebc")]
    assert start["holds"] and not start["beyond_noise"]
    assert ("overtake", top, "pta-rlhg", "td3") not in pairs, "TD3 has no overtaking test"
    above = pairs[("left_turn", "guided above unguided", "hug-rl", "pta-rl")]
    assert above["holds"] and not above["paper_holds"], "the paper's Hug-RL is below its PTA-RL"
    assert hug["paper_holds"]
    assert ("left_turn", "guided above unguided", "pa-rlhg", "td3") not in pairs
    text = ordering_markdown(ordering(table))
    row = next(r for r in text.splitlines() if r.startswith(f"| left_turn | {top}"))
    held, failed = row.split(" | ")[2:4]
    assert "TEBC: +5.0" in held and "within noise" in held and "Hug-RL: -10.0" in failed
    assert "Hug-RL - PTA-RL: +18.0 ± 5.6, fails in the paper;" in text


def test_the_dagger_row_comes_after_the_papers_and_is_left_out_of_its_ordering():
    runs = [run_tested(s, [42, 40, 41], [4, 5, 4]) for s in range(3)]
    runs += [run_tested(s, [48, 48, 49], [1, 1, 0], method="dagger") for s in range(3)]
    runs.append(run_tested(0, [36, 37, 37], [10, 9, 9], method="tebc"))
    table = table_ii(runs)
    rows = table_markdown(table).splitlines()[2:]
    assert [r.split(" | ")[0] for r in rows] == [
        "| TEBC",
        "| PTA-RLHG",
        "| DAgger (scripted labeller)",
    ]
    pairs = ordering(table)
    assert pairs and all("dagger" not in (p["method"], p["other"]) for p in pairs)
    section = "\n".join(table_section({"road_users": table}, pairs, "test"))
    assert "Beyond the paper, below its rows: DAgger (scripted labeller)" in section
    paper = _paper_markdown(list(table))
    assert "DAgger" not in paper and "| PTA-RLHG |" in paper, "no paper value for dagger"


def test_table_ii_is_rebuilt_from_the_run_units_that_table_ii_json_keeps(tmp_path):
    runs = [run_tested(s, [42, 40, 41], [4, 5, 4]) for s in range(3)]
    runs.append(run_tested(0, [36, 37, 37], [10, 9, 9], method="tebc"))
    tables = {"road_users": table_ii(runs)}
    pairs = write_tables(tmp_path, tables)
    tail = "### Each policy's test (blind spot: road_users)\n\nmade from the runs\n"
    (tmp_path / "report.md").write_text(
        "# study\n\n" + "\n".join(table_section(tables, pairs, "test")) + "\n" + tail
    )
    stored = json.loads((tmp_path / "table_ii.json").read_text())
    stored["road_users"]["tebc"]["left_turn"]["run_units"][0]["success_rate"] = 50.0
    (tmp_path / "units.json").write_text(json.dumps(stored))
    config = ReportConfig(out=str(tmp_path), from_units=str(tmp_path / "units.json"))
    text = report(config).read_text()
    assert text.startswith("# study\n") and text.endswith(tail), "the rest of the report stays"
    assert "| TEBC | 18.7 (n = 1 run) | 50.0 (n = 1 run) | " in text
    assert "PTA-RLHG - TEBC: +32.0, no interval" in text and text.count("## Table II") == 1
    rebuilt = json.loads((tmp_path / "table_ii.json").read_text())["road_users"]
    assert rebuilt["tebc"]["left_turn"]["success_rate"]["mean"] == 50.0
    assert rebuilt["pta-rlhg"]["left_turn"] == tables["road_users"]["pta-rlhg"]["left_turn"]
    again = report(config).read_text()
    assert again == text, "rebuilding twice changes nothing"
    with pytest.raises(ValueError, match="--protocol=test"):
        report(ReportConfig(out=str(tmp_path), from_units=str(tmp_path / "units.json"),
                            protocol="validation"))  # fmt: skip


def test_run_units_are_read_back_from_a_reports_per_policy_table(tmp_path):
    """The one-off for a report written before table_ii.json kept its units."""
    rows = ["| Method | scenario | seed | test episodes | Succ. (%) | Coll. (%) | Off route (%) |",
            "|---|---|---|---|---|---|---|",
            "| PTA-RLHG | left_turn | 0 | 150 | 84.0 | 6.7 | 0.0 |",
            "| PTA-RLHG | left_turn | 1 | 150 | 81.3 | 11.3 | 0.0 |",
            "| TEBC | left_turn | 0 | 150 | 73.3 | 19.3 | 0.0 |"]  # fmt: skip
    (tmp_path / "report.md").write_text(
        "### Each policy's test (blind spot: road_users)\n\n" + "\n".join(rows) + "\n\nafter\n"
    )
    old = {"distance_mean": {"mean": 53.8}, "distance_std": 10.3}
    table = {"road_users": {
        "pta-rlhg": {"left_turn": {**old, "success_rate": {"mean": (126 + 122) / 3}}},
        "tebc": {"left_turn": {**old, "success_rate": {"mean": 73.3}}},
    }}  # fmt: skip
    (tmp_path / "table_ii.json").write_text(json.dumps(table))
    with pytest.raises(ValueError, match="tebc/left_turn: the runs miss the old mean"):
        units_from_report(tmp_path / "report.md", tmp_path / "table_ii.json", "validation")
    table["road_users"]["tebc"]["left_turn"]["success_rate"]["mean"] = 110 / 1.5
    (tmp_path / "table_ii.json").write_text(json.dumps(table))
    cells = units_from_report(tmp_path / "report.md", tmp_path / "table_ii.json", "validation")
    pta = cells["road_users"]["pta-rlhg"]["left_turn"]
    assert [u["success_rate"] for u in pta["run_units"]] == [84.0, 100 * 122 / 150]
    assert [u["run"] for u in pta["run_units"]] == ["pta-rlhg-s0", "pta-rlhg-s1"]
    assert pta["protocol"] == "validation" and pta["distance_mean"] == 53.8
    assert cells["road_users"]["tebc"]["left_turn"]["run_units"][0]["run"] == "tebc"
