"""Table II's statistics and the paper's ordering check, on tables built by hand."""

import numpy as np
import pytest

from evaluation.report import difference_interval, ordering, ordering_markdown, t_interval


def cell(successes):
    return {"success_units": list(successes)}


def test_t_interval_uses_students_t_for_the_units_given():
    mean, half = t_interval([70.0, 80.0, 90.0])
    assert mean == 80.0 and half == pytest.approx(4.303 * 10 / np.sqrt(3), rel=1e-4)
    nine = [60.0, 62.0, 64.0, 66.0, 68.0, 70.0, 72.0, 74.0, 76.0]
    assert t_interval(nine)[1] == pytest.approx(2.306 * np.std(nine, ddof=1) / 3, rel=1e-4)
    assert t_interval([50.0]) == (50.0, 0.0)


def test_welchs_interval_on_a_difference():
    a, b = [80.0, 84.0, 76.0], [60.0, 70.0, 65.0, 66.0]
    diff, half = difference_interval(a, b)
    va, vb = np.var(a, ddof=1) / 3, np.var(b, ddof=1) / 4
    dof = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 3)
    assert int(dof) == 4 and diff == pytest.approx(80 - 65.25)
    assert half == pytest.approx(2.776 * np.sqrt(va + vb))
    assert difference_interval([98.0, 98.0], [98.0, 98.0]) == (0.0, 0.0)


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
    assert "PTA-RL: +18.0 ± " in text and ", fails in the paper |" in text
