"""How well a perception model reports the road users, on held-out test-protocol frames.

The scripted expert drives test-protocol episodes (the test's reset seeds, densities and blind
spot, none of them seen in training); on every frame the model's detections are matched to the
simulator's exact rows of the same kind, nearest pairs first, within ``match_radius`` metres.
Per kind: precision (matched detections / detections), recall (matched road users / road users
the frame shows apart: of pedestrians closer than 0.5 m, one blob in the frame, one counts; the
recall of every row is reported beside it), median position error [m] and median velocity error
[m/s] of the matched pairs. Velocities are those the policies get: tracked over each episode
(``policies.perception.Tracker``); the error of one frame pair's velocity is reported beside
them. Writes ``metrics.json`` and ``detections.png`` (frames with the exact rows as green rings
and the detections as red crosses).

    python -m evaluation.perception_eval --checkpoint=outputs/left_turn/perception
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import draccus
import numpy as np
import torch

from pipeline.cli import one_line_errors
from pipeline.perception import Frames, drive_frames, partly_shown
from pipeline.protocol import TEST_BLIND_SPOT, evaluation_densities, evaluation_seeds
from policies.perception import (
    KINDS,
    PerceptionModel,
    detect_frames,
    load_perception,
    track_episodes,
)


@dataclass
class PerceptionEvalConfig:
    checkpoint: str = "outputs/overtake/perception"
    """Perception checkpoint folder or Hub repo id."""
    episodes: int = 20
    """Test-protocol episodes driven by the expert (of evaluation seed ``seed``)."""
    seed: int = 0
    """Evaluation seed of the test protocol."""
    match_radius: float = 2.0
    """A detection matches a road user of its kind within this distance [m]."""
    density_low: float = 0.6
    """The test's density range (as ``evaluation.evaluate``)."""
    density_high: float = 0.8
    """The test's density range (as ``evaluation.evaluate``)."""
    out: str | None = None
    """Output folder (default <checkpoint>/eval)."""
    threads: int = 2
    """torch CPU threads."""
    progress: bool = True
    """Show a progress bar."""


def detect_all(model: PerceptionModel, frames: Frames, batch: int = 256) -> tuple:
    """The model's rows for every sample, ``(N, rows, 5)``, one frame pair each, and the same
    rows with the velocities a :class:`Tracker` gives over each episode."""
    rows, ego = detect_frames(model, frames.states, frames.speed, batch)
    return rows, track_episodes(rows, ego, frames.episode, model.config)


def match(truth: np.ndarray, found: np.ndarray, radius: float) -> list[tuple[int, int, float]]:
    """Greedy nearest pairs ``(truth row, found row, distance [m])`` within ``radius``; positions
    in metres."""
    if len(truth) == 0 or len(found) == 0:
        return []
    distance = np.linalg.norm(truth[:, None, :2] - found[None, :, :2], axis=-1)
    pairs, used_t, used_f = [], set(), set()
    for flat in np.argsort(distance, axis=None):
        i, j = np.unravel_index(flat, distance.shape)
        if distance[i, j] > radius:
            break
        if i in used_t or j in used_f:
            continue
        used_t.add(i), used_f.add(j)
        pairs.append((int(i), int(j), float(distance[i, j])))
    return pairs


COINCIDENT_M = 0.5
"""Road users of a kind whose centres lie closer than this [m] are one blob in the frame (two
pedestrians walking side by side are 1-2 pixels apart): the frame shows one of them."""


def shown_apart(rows: np.ndarray) -> np.ndarray:
    """The rows a frame can show as separate road users: of each group closer than
    ``COINCIDENT_M``, the first (nearest to the ego); positions in metres."""
    kept: list[int] = []
    for i in range(len(rows)):
        if all(np.linalg.norm(rows[i, :2] - rows[j, :2]) >= COINCIDENT_M for j in kept):
            kept.append(i)
    return rows[kept]


def perception_metrics(
    truth: np.ndarray,
    found: np.ndarray,
    position_scale: float,
    velocity_scale: float,
    radius: float,
    partly: np.ndarray | None = None,
) -> dict:
    """Per kind: counts, precision, recall (of the road users the frame shows apart,
    :func:`shown_apart`; ``recall_all`` of every row; ``recall_partly`` of the rows ``partly``
    marks, those the frame shows only in part), median position and velocity errors."""
    if partly is None:
        partly = np.zeros(truth.shape[:2], bool)
    result = {}
    for k, name in enumerate(KINDS):
        n_truth = n_found = n_matched = n_rows = n_rows_matched = n_partly = n_partly_matched = 0
        position_errors, velocity_errors = [], []
        for t_rows, f_rows, p_rows in zip(truth, found, partly, strict=True):
            t = t_rows[t_rows[:, 4] == k].copy()
            f = f_rows[f_rows[:, 4] == k].copy()
            in_part = p_rows[t_rows[:, 4] == k]
            t[:, :2] *= position_scale
            f[:, :2] *= position_scale
            t[:, 2:4] *= velocity_scale
            f[:, 2:4] *= velocity_scale
            n_rows += len(t)
            matched_rows = match(t, f, radius)
            n_rows_matched += len(matched_rows)
            n_partly += int(in_part.sum())
            n_partly_matched += sum(int(in_part[i]) for i, _, _ in matched_rows)
            t = shown_apart(t)
            pairs = match(t, f, radius)
            n_truth, n_found, n_matched = n_truth + len(t), n_found + len(f), n_matched + len(pairs)
            for i, j, d in pairs:
                position_errors.append(d)
                velocity_errors.append(float(np.linalg.norm(t[i, 2:4] - f[j, 2:4])))
        result[name] = {
            "road_users": n_truth,
            "detections": n_found,
            "precision": n_matched / n_found if n_found else None,
            "recall": n_matched / n_truth if n_truth else None,
            "rows": n_rows,
            "recall_all": n_rows_matched / n_rows if n_rows else None,
            "partly_shown": n_partly,
            "recall_partly": n_partly_matched / n_partly if n_partly else None,
            "median_position_error_m": float(np.median(position_errors))
            if position_errors
            else None,
            "median_velocity_error_mps": float(np.median(velocity_errors))
            if velocity_errors
            else None,
        }
    return result


def draw(
    frames: Frames, found: np.ndarray, model: PerceptionModel, path: Path, count: int = 6
) -> None:
    """``count`` frames with many road users, 4x, exact rows as green rings, detections as red
    crosses, in one image."""
    config = model.config
    users = (frames.objects[:, :, 4] >= 0).sum(axis=1)
    picks = np.argsort(-users, kind="stable")[: count * 20 : 20]
    tiles, scale = [], 4
    ex, ey = config.ego_pixel
    for i in picks:
        image = cv2.cvtColor(frames.states[i, 1], cv2.COLOR_GRAY2BGR)
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        for rows, colour, marker in (
            (frames.objects[i], (0, 200, 0), "ring"),
            (found[i], (0, 0, 255), "cross"),
        ):
            for dx, dy, _, _, kind in rows[rows[:, 4] >= 0]:
                x = int((ex + dx * config.position_scale * config.scaling) * scale)
                y = int((ey + dy * config.position_scale * config.scaling) * scale)
                if marker == "ring":
                    cv2.circle(image, (x, y), 7 if kind == 0 else 4, colour, 1)
                else:
                    cv2.drawMarker(image, (x, y), colour, cv2.MARKER_CROSS, 8, 1)
        tiles.append(image)
    rows_ = [np.hstack(tiles[k : k + 2]) for k in range(0, len(tiles) - 1, 2)]
    cv2.imwrite(str(path), np.vstack(rows_))


def evaluate_perception(config: PerceptionEvalConfig) -> dict:
    torch.set_num_threads(config.threads)
    model = load_perception(config.checkpoint)
    scenario = model.trained.get("scenario")
    if scenario is None:
        raise ValueError(f"{config.checkpoint} does not say which scenario it was trained on")
    seeds = evaluation_seeds(config.seed, config.episodes, protocol="test")
    densities = evaluation_densities(
        config.seed, config.episodes, config.density_low, config.density_high, protocol="test"
    )
    frames = drive_frames(
        scenario,
        seeds,
        densities,
        [TEST_BLIND_SPOT] * config.episodes,
        [0.0] * config.episodes,
        progress=config.progress,
        desc=f"{scenario} test frames",
    )
    single, found = detect_all(model, frames)
    out = Path(config.out or Path(config.checkpoint) / "eval")
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "scenario": scenario,
        "checkpoint": str(config.checkpoint),
        "protocol": {
            "name": "test",
            "seed": config.seed,
            "episodes": config.episodes,
            "blind_spot": TEST_BLIND_SPOT,
            "match_radius_m": config.match_radius,
        },
        "frames": len(frames),
        "single_pair_velocity": {
            name: kind["median_velocity_error_mps"]
            for name, kind in perception_metrics(
                frames.objects,
                single,
                model.config.position_scale,
                model.config.velocity_scale,
                config.match_radius,
            ).items()
        },
        "kinds": perception_metrics(
            frames.objects,
            found,
            model.config.position_scale,
            model.config.velocity_scale,
            config.match_radius,
            partly_shown(frames, scenario),
        ),
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    draw(frames, found, model, out / "detections.png")
    return result | {"out": str(out)}


def format_metrics(result: dict) -> str:
    lines = [f"perception on {result['frames']} test frames of {result['scenario']}:"]
    for name, m in result["kinds"].items():

        def show(value, fmt):
            return "-" if value is None else format(value, fmt)

        lines.append(
            f"  {name:<10} {m['road_users']:>6} shown, precision {show(m['precision'], '.3f')}, "
            f"recall {show(m['recall'], '.3f')} (all rows {show(m['recall_all'], '.3f')}; "
            f"{m['partly_shown']} shown in part {show(m['recall_partly'], '.3f')}), "
            f"median position error "
            f"{show(m['median_position_error_m'], '.2f')} m, velocity "
            f"{show(m['median_velocity_error_mps'], '.2f')} m/s tracked "
            f"({show(result['single_pair_velocity'][name], '.2f')} from one frame pair)"
        )
    return "\n".join(lines)


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=PerceptionEvalConfig)
    result = evaluate_perception(config)
    print(format_metrics(result))
    print(f"-> {result['out']}/metrics.json, {result['out']}/detections.png")


if __name__ == "__main__":
    main()
