"""The evaluation protocols on a tiny real checkpoint: every metric written, seeds and densities
right, validation and test apart."""

import csv
import json

import numpy as np
import pytest
import torch

from evaluation.evaluate import EvaluateConfig, default_out, evaluate
from pipeline.protocol import (
    EVALUATION_SEED_BASE,
    TEST_SEED_BASE,
    check_training_seed,
    evaluation_densities,
    evaluation_seeds,
)
from policies.checkpoint import CheckpointError, save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor


def test_evaluation_writes_every_metric_under_the_test_protocol(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run" / "pretrained_model")
    out = tmp_path / "eval"
    result = evaluate(
        EvaluateConfig(checkpoint=str(tmp_path / "run"), episodes=2, seeds=2, out=str(out))
    )
    for key in (
        "success_rate",
        "collision_rate",
        "route_off_rate",
        "wrong_destination_rate",
        "distance_mean",
        "distance_std",
        "smoothness_mean",
    ):
        assert key in result["pooled"]
    assert set(result["across_seeds"]) >= {"success_rate", "collision_rate", "distance_mean"}
    written = json.loads((out / "metrics.json").read_text())
    assert written["guidance"] == "none" and written["protocol"]["protocol"] == "test"
    assert [u["reset_seeds"] for u in written["per_seed"]] == [
        [TEST_SEED_BASE, TEST_SEED_BASE + 1],
        [TEST_SEED_BASE + 10_000, TEST_SEED_BASE + 10_001],
    ]
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    assert all(int(r["seed"]) >= TEST_SEED_BASE for r in rows)
    assert len({r["seed"] for r in rows}) == 4, "evaluation seeds get disjoint reset seeds"
    assert all(0.6 <= float(r["density"]) <= 0.8 for r in rows)
    assert all(float(r["smoothness"]) >= 0.0 for r in rows)


def test_the_validation_protocol_drives_its_own_episodes_and_says_so(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run" / "pretrained_model")
    out = tmp_path / "validation"
    options = dict(checkpoint=str(tmp_path / "run"), episodes=2, seeds=1, device="cpu")
    evaluate(EvaluateConfig(**options, protocol="validation", out=str(out)))
    assert json.loads((out / "metrics.json").read_text())["protocol"]["protocol"] == "validation"
    with (out / "episodes.csv").open() as f:
        rows = [(int(r["seed"]), float(r["density"])) for r in csv.DictReader(f)]
    densities = evaluation_densities(0, 2, 0.6, 0.8, "validation")
    assert rows == [(1_000_000 + k, round(d, 6)) for k, d in enumerate(densities)]
    copied = evaluate(EvaluateConfig(**options, out=str(tmp_path / "test"), same_as=str(out)))
    assert "same_as" not in copied, "a validation test is never taken as the test protocol's"
    with pytest.raises(ValueError, match="--protocol must be one of validation, test"):
        evaluate(EvaluateConfig(**options, protocol="held_out", out=str(tmp_path / "x")))


def test_a_test_drives_on_its_own_threads_and_gives_the_callers_back(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run" / "pretrained_model")
    options = dict(checkpoint=str(tmp_path / "run"), episodes=1, seeds=1, device="cpu")
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(EvaluateConfig(**options, out=str(tmp_path / "eval")))
        assert torch.get_num_threads() == 2
        with pytest.raises(ValueError, match="--threads must be at least 1, got 0"):
            evaluate(EvaluateConfig(**options, threads=0, out=str(tmp_path / "x")))
    finally:
        torch.set_num_threads(before)


def test_validation_and_test_seeds_are_apart_from_training_and_from_each_other():
    blocks = [
        (seeds[0], seeds[-1])
        for protocol in ("validation", "test")
        for seeds in (evaluation_seeds(e, 10_000, protocol) for e in range(100))
    ]
    assert all(
        low <= high < after for (low, high), (after, _) in zip(blocks, blocks[1:], strict=False)
    )
    assert blocks[0][0] == EVALUATION_SEED_BASE and blocks[99][1] < TEST_SEED_BASE
    assert blocks[100][0] == TEST_SEED_BASE, "every block apart, validation's below test's"
    check_training_seed(0, EVALUATION_SEED_BASE)  # every training seed lies below both
    with pytest.raises(ValueError, match="reach the evaluation seeds"):
        check_training_seed(EVALUATION_SEED_BASE - 1, 2)
    with pytest.raises(ValueError, match="outside \\[0, 100\\)"):
        evaluation_seeds(100, 1, "validation")  # would reach the test protocol's seeds
    # the validation protocol keeps the episodes every test drew up to commit 823f152
    assert evaluation_seeds(2, 3) == [1_020_000, 1_020_001, 1_020_002]
    assert evaluation_densities(2, 50, 0.6, 0.8) == list(
        np.random.default_rng(2).uniform(0.6, 0.8, 50)
    )
    assert evaluation_densities(2, 50, 0.6, 0.8, "test") != evaluation_densities(2, 50, 0.6, 0.8)


def test_a_policy_with_the_weights_of_an_earlier_test_takes_its_episodes(tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    actor = make_actor(PolicyConfig(kind="cnn"))
    for name in ("first", "same"):
        save_pretrained(actor, tmp_path / name / "pretrained_model")
    torch.manual_seed(1)
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "other" / "pretrained_model")

    def test(name, out, **options):
        settings = dict(checkpoint=str(tmp_path / name), episodes=2, seeds=1, out=str(out))
        return evaluate(EvaluateConfig(**{**settings, **options}))

    earlier = tmp_path / "first-test"
    first = test("first", earlier)
    copied = test("same", tmp_path / "copied", same_as=str(earlier))
    driven = test("same", tmp_path / "driven")
    assert copied["same_as"] == str(earlier) and "same_as" not in driven
    assert copied["pooled"] == driven["pooled"] == first["pooled"], "the copy is what driving gives"
    copy_rows = (tmp_path / "copied" / "episodes.csv").read_text()
    assert copy_rows == (tmp_path / "driven" / "episodes.csv").read_text()
    assert json.loads((tmp_path / "copied" / "metrics.json").read_text())["checkpoint"].endswith(
        "same"
    )
    assert "same_as" not in test("other", tmp_path / "o", same_as=str(earlier)), "other weights"
    longer = test("same", tmp_path / "longer", episodes=3, same_as=str(earlier))
    assert "same_as" not in longer and longer["pooled"]["episodes"] == 3, "another protocol"
    with pytest.raises(FileNotFoundError, match="--same_as"):
        test("same", tmp_path / "x", same_as=str(tmp_path / "nowhere"))


def test_a_checkpoint_of_another_scenario_is_refused(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="pta")), tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="left_turn"):
        evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "ckpt"),
                scenario="left_turn",
                episodes=1,
                seeds=1,
                out=str(tmp_path / "eval"),
            )
        )


def test_a_policy_that_never_steers_ends_at_the_wrong_destination(tmp_path):
    """Overtaking succeeds only in lane 3: holding the lane reaches the line in lane 1."""
    import torch

    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()
    save_pretrained(actor, tmp_path / "still")
    result = evaluate(
        EvaluateConfig(
            checkpoint=str(tmp_path / "still"), episodes=3, seeds=1, out=str(tmp_path / "eval")
        )
    )
    pooled = result["pooled"]
    assert pooled["success_rate"] == 0.0
    assert pooled["wrong_destination_rate"] == 1.0
    assert pooled["route_off_rate"] == 0.0
    with (tmp_path / "eval" / "episodes.csv").open() as f:
        assert all(r["wrong_destination"] == "True" for r in csv.DictReader(f))


def test_videos_film_test_episodes_without_changing_them(tmp_path, one_thread):
    """VIDEOS=1: the first failed and the first successful episode (if any), filmed from the live
    simulator; episodes.csv is byte for byte the one of the same run without videos."""
    import cv2

    from evaluation.visualize import END_FRAMES, FRAME_H, FRAME_W

    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run")
    runs = {}
    for videos in (0, 1):
        out = tmp_path / f"videos{videos}"
        runs[videos] = evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "run"),
                episodes=2,
                seeds=1,
                out=str(out),
                videos=videos,
                device="cpu",
            )
        )
    plain, filmed = tmp_path / "videos0", tmp_path / "videos1"
    assert (plain / "episodes.csv").read_text() == (filmed / "episodes.csv").read_text()
    assert not (plain / "videos").exists() and runs[0]["videos"] == []
    with (filmed / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    expected = []
    for kind, wanted in (("failed", "False"), ("success", "True")):
        first = next((r for r in rows if r["success"] == wanted), None)
        if first is not None:
            expected.append((f"{kind}_00_eval0_seed{first['seed']}.mp4", int(first["steps"])))
    assert sorted(p.name for p in (filmed / "videos").glob("*.mp4")) == sorted(
        name for name, _ in expected
    )
    for name, steps in expected:
        capture = cv2.VideoCapture(str(filmed / "videos" / name))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == steps + END_FRAMES
        ok, frame = capture.read()
        assert ok and frame.shape == (FRAME_H, FRAME_W, 3)
        assert (filmed / "videos" / name).with_suffix(".png").exists()


def test_an_unknown_device_is_refused_before_anything_runs(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run")
    with pytest.raises(ValueError, match="--device must be one of"):
        evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "run"),
                episodes=1,
                seeds=1,
                out=str(tmp_path / "e"),
                device="tpu",
            )
        )
    assert not (tmp_path / "e").exists()


def test_results_go_under_the_run_folders_name_by_default():
    assert default_out("outputs/study-demo/left_turn/tebc") == "outputs/eval/tebc"
    assert default_out("outputs/left_turn/tebc/pretrained_model/") == "outputs/eval/tebc"
    assert default_out("someone/left-turn-tebc") == "outputs/eval/left-turn-tebc"


def test_a_driver_that_reads_no_image_gets_no_camera_frame_in_any_episode():
    from pipeline.policy_eval import drive_unguided

    drawn = []

    def make_agent(env):
        def full_throttle(observation):
            drawn.append(bool(observation["image"].any()))
            return np.array([1.0], np.float32)

        return full_throttle

    seeds, densities = evaluation_seeds(0, 3), [0.6, 0.7, 0.8]
    rows = drive_unguided(make_agent, "left_turn", seeds, densities, progress=False, frames=False)
    assert len(rows) == 3 and drawn and not any(drawn), "every episode's frames stay undrawn"
    drive_unguided(make_agent, "left_turn", seeds[:1], densities[:1], progress=False)
    assert drawn[-1], "a driver on frames gets them"
