"""Sum tree and replay buffer: tree arithmetic, sampling distributions, weights, overwrite."""

import numpy as np
import pytest

from pipeline.replay import ReplayBuffer, SumTree

SHAPE = (2, 3, 4)  # small frames keep the tests fast; the buffer does not care about the size


def transitions(n, intervention=False, start=0, action_dim=1):
    """n transitions whose reward counts up from start, so a stored slot can be identified."""
    states = np.zeros((n, *SHAPE), dtype=np.uint8)
    return dict(
        state=states,
        action=np.zeros((n, action_dim), dtype=np.float32),
        reward=np.arange(start, start + n, dtype=np.float32),
        next_state=states,
        done=np.zeros(n, dtype=bool),
        is_intervention=np.broadcast_to(intervention, (n,)),
        policy_action=np.zeros((n, action_dim), dtype=np.float32),
    )


def buffer(capacity=8, **kwargs):
    return ReplayBuffer(capacity, state_shape=SHAPE, seed=0, **kwargs)


@pytest.mark.parametrize("capacity", [1, 5, 64, 1000])
def test_tree_total_after_batched_updates_with_duplicates(capacity):
    rng = np.random.default_rng(capacity)
    tree, expected = SumTree(capacity), np.zeros(capacity)
    for _ in range(50):
        idx = rng.integers(0, capacity, size=rng.integers(1, 40))
        pri = rng.random(idx.size) * 10
        tree.update(idx, pri)
        for i, p in zip(idx, pri, strict=True):  # the reference: sequential, last write wins
            expected[i] = p
        np.testing.assert_allclose(tree.total, expected.sum(), rtol=1e-12)
        np.testing.assert_array_equal(tree.get(np.arange(capacity)), expected)


def test_tree_duplicate_index_last_write_wins():
    tree = SumTree(4)
    tree.update(np.array([2, 2, 2, 0]), np.array([5.0, 1.0, 3.0, 1.0]))
    assert tree.get([2])[0] == 3.0
    assert tree.total == 4.0


@pytest.mark.parametrize("integer", [False, True])
def test_tree_find_matches_searchsorted(integer):
    rng = np.random.default_rng(1)
    capacity = 37
    tree = SumTree(capacity)
    pri = rng.integers(1, 10, capacity).astype(float) if integer else rng.random(capacity)
    pri[[3, 4, 20]] = 0.0  # empty leaves must never be found
    tree.update(np.arange(capacity), pri)
    cumsum = np.cumsum(pri)
    v = rng.random(1000) * cumsum[-1]
    if integer:  # sums are exact, so exact segment boundaries can be checked too
        v = np.concatenate([v, cumsum[:-1], [0.0]])
    np.testing.assert_array_equal(tree.find(v), np.searchsorted(cumsum, v, side="right"))


def test_tree_find_at_total_avoids_unfilled_leaves():
    tree = SumTree(10)  # 16 leaves, only 3 with priority
    tree.update(np.arange(3), np.array([0.1, 0.2, 0.3]))
    assert set(tree.find(np.array([tree.total, np.nextafter(tree.total, 0.0)]))) <= {2}


def test_sampling_follows_priorities():
    buf = buffer(4, alpha=1.0, eps=1e-9, human_bonus=0.0)
    buf.add_batch(**transitions(4))
    buf.update_priorities(np.arange(4), np.array([1.0, 2.0, -3.0, 4.0]))  # sign is ignored
    counts = np.zeros(4)
    for _ in range(200):
        counts += np.bincount(buf.sample(1000)["index"], minlength=4)
    np.testing.assert_allclose(counts / counts.sum(), [0.1, 0.2, 0.3, 0.4], atol=0.005)


def test_human_guided_sampled_more_often_at_equal_td_error():
    buf = buffer(200, human_bonus=1.0)
    buf.add_batch(**transitions(100, intervention=False))
    buf.add_batch(**transitions(100, intervention=True))
    buf.update_priorities(np.arange(200), np.full(200, 0.5))
    human = buf.sample(50_000)["is_intervention"].mean()
    # p_human / p_agent = ((0.5 + eps + 1) / (0.5 + eps)) ** 0.6, so P(human) ~= 0.66.
    ratio = ((1.5 + buf.eps) / (0.5 + buf.eps)) ** buf.alpha
    assert human == pytest.approx(ratio / (1 + ratio), abs=0.01)
    assert human > 0.6


def test_new_transitions_get_max_priority_plus_bonus():
    buf = buffer(4, alpha=1.0, eps=1e-3, human_bonus=2.0)
    buf.add_batch(**transitions(2))
    buf.update_priorities(np.array([0, 1]), np.array([0.1, 5.0]))
    buf.add_batch(**transitions(2, intervention=True))
    np.testing.assert_allclose(buf.tree.get([2, 3]), 5.0 + 1e-3 + 2.0)


def test_importance_weights_known_case():
    buf = buffer(4, alpha=1.0, beta=0.5, beta_increment=0.1, eps=1e-9, human_bonus=0.0)
    buf.add_batch(**transitions(4))
    buf.update_priorities(np.arange(4), np.array([1.0, 1.0, 1.0, 5.0]))
    batch = buf.sample(64)
    probs = np.array([1.0, 1.0, 1.0, 5.0])[batch["index"]] / 8.0
    w = (4 * probs) ** -0.5
    np.testing.assert_allclose(batch["weight"], w / w.max(), rtol=1e-5)
    # The priority-1 items have P = 1/8, the priority-5 one 5/8: weights 1 and sqrt(1/5).
    np.testing.assert_allclose(np.unique(batch["weight"]), [5**-0.5, 1.0], rtol=1e-6)
    assert buf.beta == pytest.approx(0.6)
    for _ in range(10):
        buf.sample(1)
    assert buf.beta == 1.0


def test_circular_overwrite_when_full():
    buf = buffer(5, prioritized=False)
    buf.add_batch(**transitions(3, start=0))
    buf.add_batch(**transitions(4, start=3))  # wraps: slots 0, 1 now hold rewards 5, 6
    assert len(buf) == 5
    np.testing.assert_array_equal(buf._data["reward"], [5, 6, 2, 3, 4])
    one = {k: v[0] for k, v in transitions(1, start=7).items()}
    buf.add(**one)
    np.testing.assert_array_equal(buf._data["reward"], [5, 6, 7, 3, 4])
    buf.add_batch(**transitions(12, start=100))  # more than capacity: the newest 5 remain
    assert sorted(buf._data["reward"]) == [107, 108, 109, 110, 111]
    assert set(buf.sample(500)["reward"]) == {107, 108, 109, 110, 111}


def test_prioritized_overwrite_keeps_tree_consistent():
    buf = buffer(6)
    for start in range(0, 40, 7):
        buf.add_batch(**transitions(7, intervention=start % 2 == 0, start=start))
        buf.update_priorities(np.arange(len(buf)), np.random.default_rng(start).random(len(buf)))
    assert buf.tree.total == pytest.approx(buf.tree.get(np.arange(6)).sum())
    assert buf.sample(100)["index"].max() < 6


def test_uniform_mode_is_uniform_and_unweighted():
    buf = buffer(4, prioritized=False)
    buf.add_batch(**transitions(2, intervention=True))
    buf.add_batch(**transitions(2))
    buf.update_priorities(np.arange(4), np.array([0.0, 0.0, 0.0, 100.0]))  # no effect
    batch = buf.sample(100_000)
    np.testing.assert_allclose(np.bincount(batch["index"]) / 100_000, 0.25, atol=0.01)
    np.testing.assert_array_equal(batch["weight"], 1.0)


def test_sample_batch_keys_shapes_and_dtypes():
    buf = ReplayBuffer(10, state_shape=SHAPE, action_dim=2, seed=0)
    buf.add_batch(**transitions(3, action_dim=2))
    batch = buf.sample(7)  # larger than the contents: drawn with replacement
    assert batch["state"].shape == batch["next_state"].shape == (7, *SHAPE)
    assert batch["state"].dtype == np.uint8
    assert batch["action"].shape == batch["policy_action"].shape == (7, 2)
    for key in ("reward", "done", "is_intervention", "weight"):
        assert batch[key].shape == (7,) and batch[key].dtype == np.float32
    assert batch["index"].shape == (7,) and batch["index"].max() < 3


def test_clear_errors():
    buf = buffer(4)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(2)
    good = {k: v[0] for k, v in transitions(1).items()}
    with pytest.raises(ValueError, match="state must be uint8"):
        buf.add(**{**good, "state": good["state"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"next_state must have shape \(2, 3, 4\)"):
        buf.add(**{**good, "next_state": np.zeros((3, 4), np.uint8)})
    with pytest.raises(ValueError, match="action must have shape"):
        buf.add(**{**good, "action": np.zeros(2)})
    with pytest.raises(ValueError, match="reward must be numeric"):
        buf.add(**{**good, "reward": "a lot"})
    with pytest.raises(ValueError, match="differ in length"):
        buf.add_batch(**{**transitions(3), "reward": np.zeros(2)})
    with pytest.raises(ValueError, match="shape"):
        buf.add_batch(**good)  # a single transition passed as a batch
    buf.add(**good)
    with pytest.raises(ValueError, match="out of range"):
        buf.update_priorities(np.array([1]), np.array([1.0]))
    with pytest.raises(ValueError, match="finite"):
        buf.update_priorities(np.array([0]), np.array([np.nan]))


@pytest.mark.parametrize("prioritized", [True, False])
def test_a_buffer_refilled_and_given_its_saved_state_samples_as_the_original(prioritized):
    """A resumed run refills its replay from its dataset and restores the sampling state: the
    priorities learned, beta, the largest error and the generator, past a wrap-around."""
    original = buffer(capacity=8, prioritized=prioritized)
    for start in (0, 5):  # 10 transitions: the buffer has wrapped
        original.add_batch(**transitions(5, intervention=start == 5, start=start))
    for _ in range(3):
        sample = original.sample(4)
        original.update_priorities(sample["index"], sample["reward"] - 3.0)
    state = original.state_dict()

    refilled = buffer(capacity=8, prioritized=prioritized)
    refilled.add_batch(**transitions(5, start=0))
    refilled.add_batch(**transitions(5, intervention=True, start=5))
    refilled.load_state_dict(state)
    for _ in range(3):
        a, b = original.sample(4), refilled.sample(4)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
        original.update_priorities(a["index"], a["reward"])
        refilled.update_priorities(b["index"], b["reward"])

    unrestored = buffer(capacity=8, prioritized=prioritized)
    unrestored.add_batch(**transitions(10, start=0))
    if prioritized:  # the same transitions without the state draw other batches
        assert not np.array_equal(unrestored.sample(4)["index"], original.sample(4)["index"])
    short = buffer(capacity=8, prioritized=prioritized)
    short.add_batch(**transitions(3))
    with pytest.raises(ValueError, match="not the same transitions"):
        short.load_state_dict(state)
