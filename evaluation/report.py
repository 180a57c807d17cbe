"""``make report``: the paper's Table II and figures (Section V) from the runs under a folder.

    python -m evaluation.report --runs=outputs/study-quick --out=reports/study-quick

It finds, anywhere under ``--runs``:
- fine-tuning runs (a folder with ``run.json`` and ``episodes.csv``, written by ``make finetune``);
- behaviour-cloning runs (a folder with ``pretrained_model/`` and ``train_log.csv``, written by
  ``make pretrain``): BC for a CNN actor, TEBC for a Transformer one (PTA or object-level);
- test results of either (a ``metrics.json`` written by ``make evaluate``; its ``checkpoint``
  names the run it tested).

and writes ``report.md`` with the PNG figures beside it. Table II takes the tests of one protocol
(``--protocol``: test, the default, or validation; ``pipeline.protocol.PROTOCOLS``) and the
training run as its unit: each run's test episodes (all its evaluation seeds) are pooled into one
rate, and a method's mean and 95% t-interval run across its runs (a method with one run gets no
interval and says so). ``table_ii.json`` keeps every run's unit, so that

    python -m evaluation.report --from_units=docs/results/table_ii.json --protocol=validation \
        --out=docs/results

rebuilds Table II and the ordering check from it alone. Nothing here runs a policy: what is not
on disk is reported missing, never estimated.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import matplotlib
import numpy as np

from pipeline.protocol import PROTOCOLS, TEST_BLIND_SPOT, protocol_named
from pipeline.recipes import (
    BASELINES,
    BEYOND_PAPER,
    METHODS,
    PAPER_NAMES,
    TABLE_ROWS,
    actor_kind,
)

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pipeline.cli import one_line_errors

BASELINE_KINDS = tuple(actor_kind(BASELINES["bc"].policy, o) for o in ("frames", "objects"))
"""BC's actor kinds (no Transformer): a behaviour-cloning run of one is BC, of the others TEBC."""
UNRECORDED_PROTOCOL = "validation"
"""The protocol of a test whose metrics.json names none: every test up to commit 823f152 ran on
the reset seeds and densities that now form the validation protocol."""
SCENARIOS = ("overtake", "left_turn")
PAPER_TABLE_II = {
    # method: {scenario: (collision %, success %, distance mean m, distance std m)}; CARLA.
    "td3": {"overtake": (38.7, 41.3, 78.8, 12.56), "left_turn": (58.7, 41.3, 16.5, 2.32)},
    "rlfd": {"overtake": (10.7, 78.7, 89.2, 6.02), "left_turn": (40.7, 59.3, 17.6, 2.49)},
    "hug-rl": {"overtake": (9.3, 85.3, 92.8, 2.98), "left_turn": (28.7, 79.3, 19.1, 1.05)},
    "bc": {"overtake": (6.0, 94.0, 97.6, 0.04), "left_turn": (0.0, 20.7, 7.0, 1.81)},
    "tebc": {"overtake": (2.7, 96.7, 98.4, 1.96), "left_turn": (0.0, 38.0, 11.7, 1.84)},
    "pa-rlhg": {"overtake": (2.0, 97.3, 99.3, 0.32), "left_turn": (25.3, 74.7, 20.3, 0.60)},
    "pta-rl": {"overtake": (1.3, 98.0, 99.1, 0.90), "left_turn": (18.0, 82.0, 21.3, 0.93)},
    "pta-rlhg": {"overtake": (0.0, 100.0, 99.8, 0.02), "left_turn": (4.0, 94.0, 22.8, 0.12)},
}
"""The paper's Table II, printed beside ours for comparison (numbers copied from the paper)."""


@dataclass
class ReportConfig:
    runs: str = "outputs"
    """Folder searched (recursively) for fine-tuning runs, BC runs and test results."""
    out: str = "reports/latest"
    """Folder for report.md and the figures."""
    final_episodes: int | None = None
    """Episodes at the end of each fine-tuning run for the box and bar plots (default - the
    run's unguided tail, as recorded in its run.json)."""
    smooth: int = 10
    """Moving-average window (episodes) of the training curves."""
    title: str = "PTA-RLHG study"
    """Report heading."""
    profile: str | None = None
    """Study profile named in the report (default - read from ``study.json`` under ``runs``)."""
    protocol: str = "test"
    """Whose tests Table II and the ordering check take - test (the reported tables) or
    validation (experiments; the tests up to commit 823f152)."""
    from_units: str | None = None
    """A table_ii.json with per-run units - rebuild Table II, ordering.json and the Table II
    section of the report.md in ``out`` from it alone (``runs`` is not read)."""


@dataclass
class Run:
    folder: Path
    scenario: str
    method: str
    seed: int
    guide: str = "none"
    surrogate: bool = False
    episodes: list[dict] = field(default_factory=list)
    labels_every_step: bool = False
    """The surrogate labelled every step of the guided episodes, not only its takeovers."""
    final_window: int = 0
    danger_only: bool = False
    """The surrogate took over only in danger."""
    refit_every: int = 0
    """Guided episodes between the run's refits (0 - none)."""
    tests: list[dict] = field(default_factory=list)
    """metrics.json contents of every evaluation of this run."""
    probe: list[dict] = field(default_factory=list)
    """The intervention probe over the run (``probe/curve.json``): one result per snapshot."""
    held_out_explained: float | None = None
    """A behaviour-cloned policy's held-out variance explained (its ``eval.json``)."""


CAMERA = "-camera"
"""The suffix of a row trained on the perception model's road users (``--perception=learned``)
rather than the simulator's list: ``pta-rlhg-camera`` is PTA-RLHG fine-tuned from the camera,
a row of its own beside the list-trained ``pta-rlhg`` (which is also tested from the camera)."""


def row_of(method: str, perception: str | None) -> str:
    """A run's Table II row: its method, with :data:`CAMERA` where it trained from the camera."""
    return method + CAMERA if perception == "learned" else method


def method_of(row: str) -> tuple[str, bool]:
    """A row's method, and whether it trained from the camera (:func:`row_of` undone)."""
    camera = row.endswith(CAMERA)
    return (row[: -len(CAMERA)] if camera else row), camera


def display_name(row: str) -> str:
    """A row's name in tables and figures: the paper's name of its method, and where it trained
    from the camera, ``(trained from the camera)``."""
    method, camera = method_of(row)
    name = PAPER_NAMES.get(method, method)
    return f"{name} (trained from the camera)" if camera else name


def discover(root: Path) -> list[Run]:
    runs: dict[Path, Run] = {}
    for path in sorted(root.rglob("run.json")):
        info = json.loads(path.read_text())
        if "method" not in info or not (path.parent / "episodes.csv").exists():
            continue
        with (path.parent / "episodes.csv").open() as f:
            rows = list(csv.DictReader(f))
        curve = path.parent / "probe" / "curve.json"
        runs[path.parent.resolve()] = Run(
            path.parent,
            info["scenario"],
            row_of(info["method"], info.get("perception")),
            int(info["seed"]),
            info.get("guide", "none"),
            bool(info.get("surrogate", False)),
            rows,
            bool(info.get("labels_every_step", False)),
            int(info.get("final_window", 0)),
            bool(info.get("danger_only", False)),
            int(info.get("refit_every", 0)),
            probe=json.loads(curve.read_text())["results"] if curve.exists() else [],
        )
    for path in sorted(root.rglob("train_log.csv")):
        folder = path.parent
        config_path = folder / "pretrained_model" / "config.json"
        if not config_path.exists() or (folder / "run.json").exists():
            continue
        policy = json.loads(config_path.read_text())
        summary_path = folder / "eval.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        method = "bc" if policy["kind"] in BASELINE_KINDS else "tebc"
        method = row_of(method, summary.get("perception"))
        runs[folder.resolve()] = Run(
            folder,
            policy["scenario"],
            method,
            int(summary.get("seed", 0)),
            held_out_explained=summary.get("validation_explained_variance"),
        )
    for path in sorted(root.rglob("metrics.json")):
        result = json.loads(path.read_text())
        if "protocol" not in result or "checkpoint" not in result:
            continue
        tested = Path(result["checkpoint"])
        if tested.name == "pretrained_model":
            tested = tested.parent
        run = runs.get(tested.resolve())
        if run is not None:
            run.tests.append({**result, "folder": str(path.parent)})
    return list(runs.values())


T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
       2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060,
       2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip
"""Two-sided 95% quantiles of Student's t for 1-30 degrees of freedom."""


def t95(dof: float) -> float:
    """The two-sided 95% t quantile for ``dof`` degrees of freedom (rounded down)."""
    whole = max(int(dof), 1)
    return T95[whole - 1] if whole <= len(T95) else 1.96 + 2.4 / whole


def t_interval(values: list[float]) -> tuple[float, float | None]:
    """Mean and half-width of the 95% t-interval (None with one value: no spread to measure)."""
    mean = float(np.mean(values))
    if len(values) < 2:
        return mean, None
    return mean, float(t95(len(values) - 1) * np.std(values, ddof=1) / math.sqrt(len(values)))


def difference_interval(a: list[float], b: list[float]) -> tuple[float, float | None]:
    """Mean of ``a`` minus mean of ``b`` and the half-width of Welch's 95% interval on it (None
    when either side has one value; 0 when neither side varies)."""
    diff = float(np.mean(a) - np.mean(b))
    if len(a) < 2 or len(b) < 2:
        return diff, None
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    if va + vb == 0:
        return diff, 0.0
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return diff, float(t95(dof) * math.sqrt(va + vb))


LEARNED = "learned perception"
"""The suffix of a test condition whose road users came from the perception model
(``evaluate --perception=learned``): ``road_users, learned perception``."""


def blind_spot_of(test: dict) -> str:
    """The condition a test ran under: its blind-spot mode (none, road_users, empty or black),
    followed by ``, learned perception`` where the policy read the camera through the
    perception model rather than the simulator's exact list."""
    mode = str(test["protocol"].get("blind_spot", "none"))
    learned = test["protocol"].get("perception", "exact") == "learned"
    return f"{mode}, {LEARNED}" if learned else mode


def protocol_of(test: dict) -> str:
    """The protocol a test ran under (validation or test; see :data:`UNRECORDED_PROTOCOL`)."""
    return str(test["protocol"].get("protocol", UNRECORDED_PROTOCOL))


def _mode_order(mode: str) -> tuple[bool, bool, str]:
    """The protocol's blind spot first, then its test with learned perception, then the rest."""
    return (mode.split(", ")[0] != TEST_BLIND_SPOT, mode != TEST_BLIND_SPOT, mode)


def pooled_distance(parts: list[dict]) -> tuple[float, float]:
    """Mean and std of the survival distance over every episode of ``parts`` (each with its
    ``episodes``, ``distance_mean`` and ``distance_std``): the paper's ± on distance."""
    weights = [p["episodes"] for p in parts]
    mean = float(np.average([p["distance_mean"] for p in parts], weights=weights))
    square = [p["distance_std"] ** 2 + p["distance_mean"] ** 2 for p in parts]
    return mean, math.sqrt(max(float(np.average(square, weights=weights)) - mean**2, 0.0))


def run_unit(run: Run, tests: list[dict]) -> dict:
    """One training run's unit of Table II: the episodes of all its ``tests`` (every evaluation
    seed) pooled into one success and one collision rate (%), and their distance."""
    parts = [t["pooled"] for t in tests]
    episodes = [p["episodes"] for p in parts]
    distance_mean, distance_std = pooled_distance(parts)
    return {
        "run": run.folder.name,
        "seed": run.seed,
        "episodes": int(sum(episodes)),
        **{key: 100 * float(np.average([p[key] for p in parts], weights=episodes))
           for key in ("success_rate", "collision_rate")},
        "distance_mean": distance_mean,
        "distance_std": distance_std,
    }  # fmt: skip


def cell_from_units(
    units: list[dict], protocol: str, distance: tuple[float, float] | None = None
) -> dict:
    """A Table II cell from its runs' units: success and collision as mean and 95% t-interval
    across runs (``ci95`` None with one run), distance as mean and std over all the episodes
    (from the units, or ``distance`` where they carry none)."""
    cell: dict = {
        "protocol": protocol,
        "runs": len(units),
        "episodes": int(sum(u["episodes"] for u in units)),
        "run_units": units,
    }
    for key in ("collision_rate", "success_rate"):
        mean, half = t_interval([u[key] for u in units])
        cell[key] = {"mean": mean, "ci95": half}
    if all("distance_mean" in u for u in units):
        distance = pooled_distance(units)
    if distance is None:
        raise ValueError("the run units carry no distance and none was given")
    cell["distance_mean"], cell["distance_std"] = distance
    return cell


def table_ii(runs: list[Run], blind_spot: str = TEST_BLIND_SPOT, protocol: str = "test") -> dict:
    """method -> scenario -> Table II cell, from the tests under one protocol and blind-spot
    mode (default: the test protocol's), a unit per training run."""
    units: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for run in runs:
        tests = [t for t in run.tests
                 if blind_spot_of(t) == blind_spot and protocol_of(t) == protocol]  # fmt: skip
        if tests:
            units[(run.method, run.scenario)].append(run_unit(run, tests))
    table: dict = defaultdict(dict)
    for (method, scenario), found in sorted(units.items()):
        found.sort(key=lambda u: (u["seed"], u["run"]))
        table[method][scenario] = cell_from_units(found, protocol)
    return dict(table)


def _ordered(methods) -> list[str]:
    """Rows in Table II's order, the camera-trained ones (:data:`CAMERA`) after the list's."""
    return sorted(set(methods), key=_row_rank)


def _row_rank(row: str) -> tuple[bool, int, str]:
    method, camera = method_of(row)
    rank = TABLE_ROWS.index(method) if method in TABLE_ROWS else len(TABLE_ROWS)
    return camera, rank, method


def _interval(metric: dict) -> str:
    """``mean ± half-width``, or the mean marked as one run's."""
    if metric["ci95"] is None:
        return f"{metric['mean']:.1f} (n = 1 run)"
    return f"{metric['mean']:.1f} ± {metric['ci95']:.1f}"


def table_markdown(table: dict) -> str:
    """Table II in the paper's layout: a row per method, Coll., Succ. and Dis. per scenario."""
    scenarios = [s for s in SCENARIOS if any(s in row for row in table.values())]
    head = "| Method | " + " | ".join(
        f"{s} Coll. (%) | {s} Succ. (%) | {s} Dis. (m)" for s in scenarios
    )
    lines = [head + " |", "|---" * (1 + 3 * len(scenarios)) + "|"]
    for method in _ordered(table):
        cells = []
        for scenario in scenarios:
            cell = table[method].get(scenario)
            if cell is None:
                cells += ["not run"] * 3
                continue
            cells += [
                _interval(cell["collision_rate"]),
                _interval(cell["success_rate"]),
                f"{cell['distance_mean']:.1f} ± {cell['distance_std']:.1f}",
            ]
        lines.append(f"| {display_name(method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def units_markdown(table: dict) -> str:
    """Each cell's runs: how many, their test episodes, and each run's success and collisions."""
    lines = ["| Method | scenario | runs | test episodes | Succ. per run (%) | Coll. per run (%) |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for method in _ordered(table):
        for scenario in (s for s in SCENARIOS if s in table[method]):
            cell = table[method][scenario]
            rates = {key: ", ".join(f"{u[key]:.1f}" for u in cell["run_units"])
                     for key in ("success_rate", "collision_rate")}  # fmt: skip
            lines.append(
                f"| {display_name(method)} | {scenario} | {cell['runs']} | "
                f"{cell['episodes']} | {rates['success_rate']} | {rates['collision_rate']} |"
            )
    return "\n".join(lines)


PAPER_ROWS = tuple(m for m in TABLE_ROWS if m not in BEYOND_PAPER)
"""Table II's rows that are the paper's: the ones its ordering check compares."""
GUIDED = tuple(m for m in PAPER_ROWS if m in METHODS and METHODS[m].guidance)
UNGUIDED = tuple(m for m in PAPER_ROWS if m in METHODS and not METHODS[m].guidance)
BC_STARTS = {m: METHODS[m].init for m in GUIDED if METHODS[m].pretrained}
"""The behaviour-cloning policy each pretrained guided method starts from."""


def _success_units(cell: dict) -> list[float]:
    return [u["success_rate"] for u in cell["run_units"]]


def ordering(table: dict) -> list[dict]:
    """The paper's Table II ordering in test success, pair by pair per scenario: PTA-RLHG at or
    above every other method, each guided method above each unguided one, each pretrained
    guided method above its BC start. A pair is ``beyond_noise`` when Welch's 95% interval on
    the difference across training runs excludes 0 (no interval - ``ci95`` None - where a side
    has one run), ``paper_holds`` when the paper's own Table II keeps it (not every pair does);
    pairs with a method not in ``table`` are left out, and so are the rows beyond the paper
    (``BEYOND_PAPER``: the paper claims nothing of them)."""
    claims = [
        ("PTA-RLHG at or above every other method", "pta-rlhg", m, True)
        for m in PAPER_ROWS
        if m != "pta-rlhg"
    ]
    claims += [("guided above unguided", g, u, False) for g in GUIDED for u in UNGUIDED]
    claims += [("pretrained guided above its BC start", g, b, False)
               for g, b in BC_STARTS.items()]  # fmt: skip
    pairs = []
    for scenario in SCENARIOS:
        for claim, a, b, ties_hold in claims:
            first, second = table.get(a, {}).get(scenario), table.get(b, {}).get(scenario)
            if first is None or second is None:
                continue
            units = _success_units(first), _success_units(second)
            diff, half = difference_interval(*units)
            holds = diff >= 0 if ties_hold else diff > 0
            paper = PAPER_TABLE_II[a][scenario][1] - PAPER_TABLE_II[b][scenario][1]
            pairs.append({"scenario": scenario, "claim": claim, "method": a, "other": b,
                          "runs": [len(u) for u in units], "difference": diff, "ci95": half,
                          "holds": bool(holds),
                          "beyond_noise": bool(half is not None and half > 0 and abs(diff) > half),
                          "paper_holds": bool(paper >= 0 if ties_hold else paper > 0)})  # fmt: skip
    return pairs


def _pair_text(pair: dict) -> str:
    """``A - B: +d ± h`` and what it means (within noise, one run, the paper's own verdict)."""
    names = [display_name(m) for m in (pair["method"], pair["other"])]
    text = f"{names[0]} - {names[1]}: {pair['difference']:+.1f}"
    if pair["ci95"] is None:
        single = " and ".join(n for n, runs in zip(names, pair["runs"], strict=True) if runs < 2)
        text += f", no interval ({single}: n = 1 run)"
    else:
        text += f" ± {pair['ci95']:.1f}" + ("" if pair["beyond_noise"] or not pair["ci95"]
                                              else ", within noise")  # fmt: skip
    if not pair["paper_holds"]:
        text += ", fails in the paper too" if not pair["holds"] else ", fails in the paper"
    return text


def ordering_markdown(pairs: list[dict]) -> str:
    """One row per (scenario, claim): the pairs it holds for and those it fails for."""
    lines = ["| scenario | claim | holds | fails |", "|---|---|---|---|"]
    rows: dict[tuple[str, str], dict[bool, list[str]]] = defaultdict(lambda: defaultdict(list))
    for pair in pairs:
        rows[(pair["scenario"], pair["claim"])][pair["holds"]].append(_pair_text(pair))
    for (scenario, claim), split in rows.items():
        held, failed = "; ".join(split[True]) or "-", "; ".join(split[False]) or "-"
        lines.append(f"| {scenario} | {claim} | {held} | {failed} |")
    return "\n".join(lines)


def tests_markdown(
    runs: list[Run], blind_spot: str = TEST_BLIND_SPOT, protocol: str = "test"
) -> str:
    """Each tested policy's pooled test result under one protocol and blind-spot mode, a row
    per policy, and for a behaviour-cloned one the fraction of its held-out actions' variance it
    explains."""
    lines = ["| Method | scenario | seed | test episodes | Succ. (%) | Coll. (%) | Off route (%) "
             "| held-out var. expl. |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for run in sorted(runs, key=lambda r: (r.scenario, _row_rank(r.method), r.seed)):
        for test in run.tests:
            if blind_spot_of(test) != blind_spot or protocol_of(test) != protocol:
                continue
            pooled = test["pooled"]
            lines.append(
                f"| {display_name(run.method)} | {run.scenario} | {run.seed} | "
                f"{pooled['episodes']} | {100 * pooled['success_rate']:.1f} | "
                f"{100 * pooled['collision_rate']:.1f} | {100 * pooled['route_off_rate']:.1f} | "
                f"{'-' if run.held_out_explained is None else f'{run.held_out_explained:.3f}'} |"
            )
    return "\n".join(lines)


def stage_of(trial: str) -> str:
    """The pipeline stage of a study trial, from its name (``overtake/pta-rlhg-s0/test``)."""
    parts = trial.split("/")
    if parts[-1] == "record":
        return "record"
    if len(parts) == 2 and parts[-1] == "perception":
        return "perception"
    if len(parts) == 2 and parts[-1] in ("bc", "tebc"):
        return "behaviour cloning"
    if parts[-1].startswith("test"):
        return "test"
    return "probe" if parts[-1] == "probe" else "fine-tuning"


def cost_markdown(root: Path) -> str | None:
    """The study's cost: each sitting's wall time (``study.json``) and the trial time by stage
    and scenario (every ``trial.json``); None when ``root`` holds no study trial."""
    times: dict[tuple[str, str], list[float]] = defaultdict(list)
    for path in root.rglob("trial.json"):
        trial = json.loads(path.read_text())
        scenario = trial["trial"].split("/")[0]
        times[(stage_of(trial["trial"]), scenario)].append(float(trial["seconds"]))
    if not times:
        return None
    lines = []
    study = root / "study.json"
    sittings = json.loads(study.read_text()).get("sittings", []) if study.exists() else []
    for sitting in sittings:
        lines.append(
            f"- sitting started {sitting['started']}: {sitting['seconds'] / 60:.1f} min wall time, "
            f"{sitting['ran']} trials ran, {sitting['skipped']} finished before"
        )
    lines += [""] if lines else []
    lines += ["| stage | scenario | trials | trial time (min) | longest trial (min) |",
              "|---|---|---|---|---|"]  # fmt: skip
    stages = ("record", "perception", "behaviour cloning", "fine-tuning", "test", "probe")
    for (stage, scenario), seconds in sorted(
        times.items(), key=lambda item: (stages.index(item[0][0]), item[0][1])
    ):
        lines.append(
            f"| {stage} | {scenario} | {len(seconds)} | {sum(seconds) / 60:.1f} | "
            f"{max(seconds) / 60:.1f} |"
        )
    total = [t for seconds in times.values() for t in seconds]
    lines.append(f"| all | | {len(total)} | {sum(total) / 60:.1f} | {max(total) / 60:.1f} |")
    return "\n".join(lines)


def _paper_markdown(methods: list[str]) -> str:
    lines = [
        "| Method | overtake Coll. | overtake Succ. | overtake Dis. | left_turn Coll. | "
        "left_turn Succ. | left_turn Dis. |",
        "|---|---|---|---|---|---|---|",
    ]
    for method in _ordered(set(methods) | set(PAPER_TABLE_II)):
        if method not in PAPER_TABLE_II:
            continue
        cells = []
        for scenario in SCENARIOS:
            c, s, d, sd = PAPER_TABLE_II[method][scenario]
            cells += [f"{c:.1f}", f"{s:.1f}", f"{d:.1f} ± {sd:.2f}"]
        lines.append(f"| {PAPER_NAMES[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _moving_average(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(values) < window:
        return values
    kernel = np.ones(window) / window
    head = np.cumsum(values[: window - 1]) / np.arange(1, window)
    return np.concatenate([head, np.convolve(values, kernel, mode="valid")])


def _series(
    runs: list[Run], key: str, smooth: int, guided_only: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over seeds of a smoothed per-episode column, cut to the shortest run
    (``guided_only``: the episodes a guide supervised, before the unguided tail)."""
    rows = [[e for e in r.episodes if e["guided"] == "True"] if guided_only else r.episodes
            for r in runs]  # fmt: skip
    length = min(len(r) for r in rows)
    curves = np.array(
        [_moving_average(np.array([float(e[key]) for e in r[:length]]), smooth) for r in rows]
    )
    return curves.mean(axis=0), curves.std(axis=0)


def _unguided_from(runs: list[Run]) -> int | None:
    """First episode of the unguided tail of guided runs (None if no run was guided)."""
    starts = [
        next(k for k, e in enumerate(r.episodes) if e["guided"] != "True")
        for r in runs
        if any(e["guided"] == "True" for e in r.episodes)
        and any(e["guided"] != "True" for e in r.episodes)
    ]
    return min(starts) if starts else None


def _final(run: Run, key: str, window: int | None) -> list[float]:
    n = window or run.final_window or len(run.episodes)
    return [float(e[key]) for e in run.episodes[-n:]]


def figures(runs: list[Run], out: Path, config: ReportConfig) -> dict[str, list[str]]:
    """PNG figures per scenario; returns scenario -> file names."""
    made: dict[str, list[str]] = defaultdict(list)
    trained = [r for r in runs if r.episodes]
    for scenario in SCENARIOS:
        here = [r for r in trained if r.scenario == scenario]
        by_method: dict[str, list[Run]] = defaultdict(list)
        for run in here:
            by_method[run.method].append(run)
        if _ordered(by_method):
            made[scenario] += _training_curves(scenario, here, by_method, out, config)
            made[scenario].append(_final_episodes(scenario, by_method, out, config))
            made[scenario] += _intervention_curve(scenario, by_method, out, config)
        tested = [r for r in runs if r.scenario == scenario and r.tests]
        if tested:
            made[scenario].append(_smoothness_histogram(scenario, tested, out, config.protocol))
    return dict(made)


def _training_curves(scenario, here, by_method, out: Path, config: ReportConfig) -> list[str]:
    """Fig. 5-6: training reward and distance, mean and seed band per method."""
    names = []
    for key, label in (("return", "episode reward"), ("distance", "distance (m)")):
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for method in _ordered(by_method):
            mean, std = _series(by_method[method], key, config.smooth)
            x = np.arange(len(mean))
            ax.plot(x, mean, label=display_name(method))
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        tail = _unguided_from(here)
        if tail is not None:
            ax.axvline(tail, color="grey", linestyle="--", linewidth=1)
            ax.text(tail, ax.get_ylim()[1], " guidance off", va="top", fontsize=7)
        names.append(
            _finish(
                fig,
                ax,
                out / f"{scenario}-training-{key}.png",
                xlabel="episode",
                ylabel=label,
                title=f"{scenario}: training {label}",
            )
        )
    return names


def _final_episodes(scenario, by_method, out: Path, config: ReportConfig) -> str:
    """The final episodes' reward box plot and distance bars per method."""
    methods = _ordered(by_method)
    fig, (box, bars) = plt.subplots(1, 2, figsize=(9, 3.6))

    def pooled(method: str, key: str) -> list[float]:
        return sum((_final(r, key, config.final_episodes) for r in by_method[method]), [])

    rewards = [pooled(m, "return") for m in methods]
    box.boxplot(rewards)
    box.set_xticks(range(1, len(methods) + 1), [display_name(m) for m in methods])
    box.set(ylabel="episode reward", title="final episodes: reward")
    distances = [np.mean(pooled(m, "distance")) for m in methods]
    spread = [np.std(pooled(m, "distance")) for m in methods]
    bars.bar(range(len(methods)), distances, yerr=spread, capsize=3)
    bars.set_xticks(range(len(methods)), [display_name(m) for m in methods])
    bars.set(ylabel="distance (m)", title="final episodes: distance")
    for ax in (box, bars):
        ax.tick_params(axis="x", labelrotation=45, labelsize=7)
    name = f"{scenario}-final-episodes.png"
    _save(fig, out / name)
    return name


def _intervention_curve(scenario, by_method, out: Path, config: ReportConfig) -> list[str]:
    """Fig. 7: interventions per guided episode of the guided methods (none without them)."""
    guided = [m for m in _ordered(by_method) if any(r.guide != "none" for r in by_method[m])]
    if not guided:
        return []
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method in guided:
        mean, std = _series(by_method[method], "interventions", config.smooth, guided_only=True)
        x = np.arange(len(mean))
        ax.plot(x, mean, label=display_name(method))
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    names = [
        _finish(
            fig,
            ax,
            out / f"{scenario}-interventions.png",
            xlabel="guided episode",
            ylabel="interventions per episode",
            title=f"{scenario}: intervention frequency (guided episodes)",
        )
    ]
    probed = [m for m in guided if all(r.probe for r in by_method[m])]
    if probed:
        names.append(_probe_curve(scenario, by_method, probed, out))
    return names


def _probe_curve(scenario, by_method, methods: list[str], out: Path) -> str:
    """Fig. 7 without the episode noise: the probe's takeovers per episode at each snapshot
    (the same fixed episodes for all), mean and seed band per method."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method in methods:
        curves = [[r["interventions_per_episode"] for r in run.probe] for run in by_method[method]]
        length = min(len(c) for c in curves)
        values = np.array([c[:length] for c in curves])
        x = [r["run_episode"] for r in by_method[method][0].probe[:length]]
        mean, std = values.mean(axis=0), values.std(axis=0)
        ax.plot(x, mean, marker="o", label=display_name(method))
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    episodes = by_method[methods[0]][0].probe[0]["episodes"]
    ax.set_ylim(bottom=0)
    tail = _unguided_from([run for m in methods for run in by_method[m]])
    if tail is not None:
        ax.axvline(tail, color="grey", linestyle="--", linewidth=1)
        ax.text(tail, ax.get_ylim()[1], " guidance off", va="top", fontsize=7)
    return _finish(
        fig,
        ax,
        out / f"{scenario}-interventions-probe.png",
        xlabel="fine-tuning episode (snapshot)",
        ylabel="takeovers per probe episode",
        title=f"{scenario}: surrogate takeovers on {episodes} fixed episodes",
    )


def _smoothness_histogram(scenario, tested: list[Run], out: Path, protocol: str) -> str:
    """Fig. 8: the test episodes' mean |acceleration| per method, under one protocol."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    tested_methods: dict[str, list[float]] = defaultdict(list)
    for run in tested:
        for test in run.tests:
            if protocol_of(test) == protocol:
                tested_methods[run.method] += _smoothness(Path(test["folder"]))
    for method in _ordered(tested_methods):
        ax.hist(
            tested_methods[method],
            bins=20,
            histtype="step",
            density=True,
            label=display_name(method),
        )
    axis = "lateral" if scenario == "overtake" else "longitudinal"
    return _finish(
        fig,
        ax,
        out / f"{scenario}-smoothness.png",
        xlabel=f"mean |{axis} acceleration| per test episode (m/s²)",
        ylabel="frequency density",
        title=f"{scenario}: driving smoothness (test)",
    )


def _smoothness(folder: Path) -> list[float]:
    path = folder / "episodes.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return [float(r["smoothness"]) for r in csv.DictReader(f)]


def _finish(fig, ax, path: Path, **labels) -> str:
    """Label the axes, add the legend, save the figure; returns its file name."""
    ax.set(**labels)
    ax.legend(fontsize=7)
    _save(fig, path)
    return path.name


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _profile(root: Path, given: str | None) -> str:
    if given:
        return given
    study = root / "study.json"
    if study.exists():
        return json.loads(study.read_text()).get("profile", "unknown")
    return "none (runs made outside make reproduce)"


TABLE_SECTION = "## Table II"
"""The heading that opens report.md's Table II section (``--from_units`` rewrites it)."""
TABLE_SECTION_END = ("### Each policy's test", "The paper's Table II (CARLA")
"""What may follow the section: the per-policy table (made from the runs), or the paper's."""


def table_section(
    tables: dict, pairs: list[dict], protocol: str, rebuilt_by: str | None = None
) -> list[str]:
    """report.md's Table II section: the protocol, a table and its runs per blind-spot mode,
    and the ordering check (``rebuilt_by``: the command that rebuilt it from run units)."""
    about = PROTOCOLS[protocol]
    lines = [
        f"{TABLE_SECTION}: {protocol} protocol",
        "",
        *(
            [f"Rebuilt from the per-run units of table_ii.json by `{rebuilt_by}`.", ""]
            if rebuilt_by
            else []
        ),  # fmt: skip
        f"The {protocol} protocol (`make evaluate PROTOCOL={protocol}`; reset seeds from "
        f"{about.seed_base:,}, {about.about}): no guidance, traffic density 60-80% of training, "
        "seeds disjoint from training and from the other protocol's, the camera's blind spot as "
        "named. Coll. and Succ.: mean ± 95% t-interval across training runs, each run's test "
        "episodes (all its evaluation seeds) pooled into one rate; a method with one run shows "
        "its rate and *n = 1 run*, no interval. Dis.: mean ± std over the test episodes.",
        "",
    ]
    if not tables:
        lines += [f"No test results under the {protocol} protocol found "
                  f"(`make evaluate PROTOCOL={protocol}`).", ""]  # fmt: skip
    beyond = [m for m in BEYOND_PAPER if any(m in table for table in tables.values())]
    if beyond:
        names = ", ".join(display_name(m) for m in beyond)
        lines += [f"Beyond the paper, below its rows: {names} (a reference method, not the "
                  "paper's: `pipeline.recipes.BEYOND_PAPER`); the ordering check and the paper's "
                  "table leave it out.", ""]  # fmt: skip
    for mode, table in tables.items():
        lines += [f"### Blind spot: {mode}", "", table_markdown(table), "",
                  units_markdown(table), ""]  # fmt: skip
    if pairs:
        lines += [
            f"### The paper's ordering, checked (blind spot: {TEST_BLIND_SPOT})",
            "",
            "Differences in test success (points): mean over one method's training runs minus "
            "the other's, ± Welch's 95% interval across runs; *within noise* where the interval "
            "holds 0; *no interval* where a side has one run; *fails in the paper* where the "
            "paper's own Table II does not keep the pair.",
            "",
            ordering_markdown(pairs),
            "",
        ]
    return lines


def write_tables(out: Path, tables: dict) -> list[dict]:
    """``table_ii.json`` (every cell with its run units) and ``ordering.json`` into ``out``;
    returns the ordering's pairs."""
    (out / "table_ii.json").write_text(json.dumps(tables, indent=2) + "\n")
    pairs = ordering(tables.get(TEST_BLIND_SPOT, {}))
    (out / "ordering.json").write_text(json.dumps(pairs, indent=2) + "\n")
    return pairs


def report(config: ReportConfig) -> Path:
    """Write report.md, its figures, table_ii.json and ordering.json (``--from_units``: see
    :func:`rebuild_from_units`); returns report.md's path."""
    protocol_named(config.protocol)
    if config.from_units:
        return rebuild_from_units(config)
    root = Path(config.runs)
    if not root.is_dir():
        raise FileNotFoundError(f"--runs={root} is not a folder")
    runs = discover(root)
    if not runs:
        raise FileNotFoundError(
            f"no fine-tuning run (run.json), BC run (train_log.csv) or test result under {root}"
        )
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    # the protocol's blind spot first, the stress tests after it
    tests = [t for r in runs for t in r.tests if protocol_of(t) == config.protocol]
    modes = sorted({blind_spot_of(t) for t in tests}, key=_mode_order)
    tables = {mode: table_ii(runs, mode, config.protocol) for mode in modes}
    made = figures(runs, out, config)
    pairs = write_tables(out, tables)
    lines = [
        f"# {config.title}",
        "",
        f"Made by `make report RUNS={root}` on {time.strftime('%Y-%m-%d')}; study profile: "
        f"**{_profile(root, config.profile)}**. Simulator: highway-env (the paper used CARLA).",
        "",
        *table_section(tables, pairs, config.protocol),
    ]
    for mode in (TEST_BLIND_SPOT, f"{TEST_BLIND_SPOT}, {LEARNED}"):
        if mode in tables:
            lines += [f"### Each policy's test (blind spot: {mode})", "",
                      tests_markdown(runs, mode, config.protocol), ""]  # fmt: skip
    lines += [
        "The paper's Table II (CARLA, 500 episodes per run, a person as guide), for comparison:",
        "",
        _paper_markdown([m for t in tables.values() for m in t]),
        "",
        *(["## What the study cost", "", cost, ""] if (cost := cost_markdown(root)) else []),
        "## Runs and their guides",
        "",
        "| Method | scenario | seed | episodes | guide | final episodes: return | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in sorted(runs, key=lambda r: (r.scenario, _row_rank(r.method), r.seed)):
        if run.episodes:
            labels = "; labels every step" if run.labels_every_step else ""
            labels += "; takes over only in danger" if run.danger_only else ""
            labels += f"; actor re-cloned every {run.refit_every}" if run.refit_every else ""
            guide = (
                f"surrogate human (a scripted stand-in, not a person{labels})"
                if run.surrogate
                else ("a person" if run.guide in ("keyboard", "gamepad") else run.guide)
            )
            final = _final(run, "return", config.final_episodes)
            success = np.mean([e["success"] == "True" for e in run.episodes[-len(final) :]])
            lines.append(
                f"| {display_name(run.method)} | {run.scenario} | {run.seed} | "
                f"{len(run.episodes)} | {guide} | {np.mean(final):.2f} (last {len(final)}) | "
                f"{success:.0%} |"
            )
        else:
            lines.append(
                f"| {display_name(run.method)} | {run.scenario} | {run.seed} | "
                "behaviour cloning | demonstrations | - | - |"
            )
    for scenario, names in made.items():
        lines += ["", f"## Figures: {scenario}", ""]
        lines += [f"![{name}]({name})" for name in names]
    lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def rebuild_from_units(config: ReportConfig) -> Path:
    """Table II, ``ordering.json`` and the Table II section of ``--out``'s report.md, rebuilt
    from the run units of ``--from_units`` alone: for a study whose runs are not on disk. The
    rest of that report.md (each policy's test, the runs, the figures: made from the runs) is
    kept as it is. Returns report.md's path."""
    source, out = Path(config.from_units), Path(config.out)
    if not source.exists():
        raise FileNotFoundError(f"--from_units={source} is missing (give a table_ii.json)")
    path = out / "report.md"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: --from_units rewrites a report's Table II")
    stored = json.loads(source.read_text())
    tables = {
        mode: {method: {scenario: _rebuilt(cell, config.protocol, f"{mode}/{method}/{scenario}")
                        for scenario, cell in row.items()}
               for method, row in table.items()}
        for mode, table in stored.items()
    }  # fmt: skip
    text = path.read_text()
    start = text.find("\n" + TABLE_SECTION)
    ends = [i for i in (text.find("\n" + end, start + 1) for end in TABLE_SECTION_END) if i > 0]
    if start < 0 or not ends:
        raise ValueError(f"{path} has no {TABLE_SECTION!r} section to rewrite")
    command = (f"python -m evaluation.report --from_units={source} "
               f"--protocol={config.protocol} --out={out}")  # fmt: skip
    pairs = write_tables(out, tables)
    section = "\n".join(table_section(tables, pairs, config.protocol, command))
    path.write_text(text[: start + 1] + section + text[min(ends) :])
    return path


def _rebuilt(cell: dict, protocol: str, where: str) -> dict:
    """A stored Table II cell recomputed from its run units (its distance kept where the units
    carry none)."""
    if "run_units" not in cell:
        raise ValueError(f"--from_units: {where} has no run_units; see units_from_report")
    if cell.get("protocol") != protocol:
        raise ValueError(
            f"--from_units: {where} was measured under the {cell.get('protocol')} protocol; "
            f"pass --protocol={cell.get('protocol')}"
        )
    distance = (cell["distance_mean"], cell["distance_std"])
    return cell_from_units(cell["run_units"], protocol, distance)


def units_from_report(report_md: Path, table_json: Path, protocol: str) -> dict:
    """Table II with per-run units, for a report written before table_ii.json kept them: each
    run's success and collisions from report.md's "Each policy's test" table (rates of k test
    episodes, printed to 0.1 points: read back as whole counts), each cell's distance from the
    old table_ii.json, whose means the units must reproduce. Written once for docs/results (the
    quick study of commit 16f30ba, whose tests ran on the validation protocol's seeds):

        python -c "import json; from pathlib import Path; from evaluation.report import *; \
            t = units_from_report(Path('docs/results/report.md'), \
            Path('docs/results/table_ii.json'), 'validation'); \
            Path('docs/results/table_ii.json').write_text(json.dumps(t, indent=2) + '\\n')"
    """
    text, old = report_md.read_text(), json.loads(table_json.read_text())
    method_of = {name: method for method, name in PAPER_NAMES.items()}
    tables: dict = {}
    for mode, table in old.items():
        heading = f"### Each policy's test (blind spot: {mode})\n\n"
        if heading not in text:
            raise ValueError(f"{report_md} has no per-policy table for blind spot {mode}")
        rows = text.split(heading, 1)[1].split("\n\n", 1)[0].splitlines()[2:]
        units: dict[tuple[str, str], list[dict]] = defaultdict(list)
        for row in rows:
            name, scenario, seed, episodes, success, collision = row.strip("| ").split(" | ")[:6]
            method, n = method_of[name], int(episodes)
            units[(method, scenario)].append({
                "run": f"{method}-s{seed}" if method in METHODS else method, "seed": int(seed),
                "episodes": n,
                **{key: 100 * round(float(rate) * n / 100) / n
                   for key, rate in (("success_rate", success), ("collision_rate", collision))},
            })  # fmt: skip
        tables[mode] = {}
        for method, row in table.items():
            tables[mode][method] = {}
            for scenario, cell in row.items():
                found = units[(method, scenario)]
                if abs(np.mean([u["success_rate"] for u in found])
                       - cell["success_rate"]["mean"]) > 1e-6:  # fmt: skip
                    raise ValueError(f"{mode}/{method}/{scenario}: the runs miss the old mean")
                distance = (cell["distance_mean"]["mean"], cell["distance_std"])
                tables[mode][method][scenario] = cell_from_units(found, protocol, distance)
    return tables


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=ReportConfig)
    path = report(config)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
