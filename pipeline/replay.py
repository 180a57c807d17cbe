"""Replay buffer for human-guided TD3, with prioritized replay that favours human-guided data.

Priority of transition i (Hug-RL style prioritized replay, paper Sec. III):

    p_i = (|td_i| + eps + human_bonus * I_i) ** alpha

where ``I_i`` is 1 when a human was in control at that step. A new transition gets the largest
``|td| + eps`` seen so far in place of ``|td_i|``, so it is replayed at least once soon. Sampling
is stratified over the sum tree: P(i) = p_i / sum_j p_j, and the importance-sampling weight is
``w_i = (N * P(i)) ** -beta``, divided by the largest weight in the batch. ``beta`` moves toward
1 by ``beta_increment`` after every :meth:`ReplayBuffer.sample` call.

Sampling is always with replacement, so a batch larger than the buffer's contents is allowed.
States and next states are both stored in the policy state's dtype: uint8 frames (at the paper's
capacity of 38,400 with (2, 45, 80) frames that is about 553 MB, allocated lazily by the OS as
the buffer fills) or float32 object-level rows (17 x 5: 13 MB).
"""

from __future__ import annotations

import numpy as np
import torch

KEYS = (
    "state",
    "action",
    "reward",
    "next_state",
    "done",
    "is_intervention",
    "policy_action",
    "guide_action",
    "is_labelled",
)


def _pack(*columns, guide_action=None, is_labelled=None) -> dict:
    """The transition's columns (``KEYS`` order); without the guide's labels it labelled what it
    drove."""
    item = dict(zip(KEYS[:-2], columns, strict=True))
    item["guide_action"] = item["action"] if guide_action is None else guide_action
    item["is_labelled"] = item["is_intervention"] if is_labelled is None else is_labelled
    return item


class SumTree:
    """Binary sum tree over ``capacity`` leaves, updated and searched in batches."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._leaves = 1 << max(0, (self.capacity - 1).bit_length())
        self._depth = self._leaves.bit_length() - 1
        # Node k has children 2k and 2k+1; the root is node 1 and the leaves start at _leaves.
        self._tree = np.zeros(2 * self._leaves, dtype=np.float64)
        self._pairs = self._tree.reshape(-1, 2)  # row k is the children of node k (a view)

    @property
    def total(self) -> float:
        """Sum of all priorities."""
        return float(self._tree[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        """Priorities of the given leaves."""
        return self._tree[self._leaves + np.asarray(indices, dtype=np.int64)]

    def update(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Set leaf priorities (the last value wins for a repeated index) and refresh parents."""
        indices = np.asarray(indices, dtype=np.int64).ravel()
        priorities = np.asarray(priorities, dtype=np.float64).ravel()
        if indices.shape != priorities.shape:
            raise ValueError(f"{indices.size} indices but {priorities.size} priorities")
        if indices.size == 0:
            return
        if indices.min() < 0 or indices.max() >= self.capacity:
            raise ValueError(f"leaf index out of range [0, {self.capacity})")
        if not np.all(np.isfinite(priorities)) or priorities.min() < 0:
            raise ValueError("priorities must be finite and >= 0")
        # numpy does not promise which duplicate wins in a fancy assignment, so keep the last.
        uniq, first_from_end = np.unique(indices[::-1], return_index=True)
        nodes = uniq + self._leaves
        self._tree[nodes] = priorities[::-1][first_from_end]
        # Parents are recomputed from their (already final) children, so repeated parents just
        # write the same value twice and repeated updates never accumulate rounding drift.
        for _ in range(self._depth):
            nodes = nodes >> 1
            children = self._pairs[nodes]
            self._tree[nodes] = children[:, 0] + children[:, 1]

    def find(self, prefix_sums: np.ndarray) -> np.ndarray:
        """Leaf index i with cumsum[i-1] <= v < cumsum[i] for each prefix sum v, all at once."""
        v = np.array(prefix_sums, dtype=np.float64).ravel()
        nodes = np.ones(v.shape, dtype=np.int64)
        for _ in range(self._depth):
            left = 2 * nodes
            left_sum = self._tree[left]
            # Never step into an empty right subtree: float rounding near the total could
            # otherwise land on a zero-priority (unfilled) leaf.
            right = (v >= left_sum) & (self._tree[left + 1] > 0)
            v -= np.where(right, left_sum, 0.0)
            nodes = left + right
        return nodes - self._leaves


class ReplayBuffer:
    """Circular replay buffer of (s, a, r, s', done, I, a_policy, a_guide, labelled), uniform or
    prioritized. ``a_guide`` and ``labelled`` are the guide's action or label for s and whether
    it gave one (default - ``a`` and ``I``: it labels what it drives)."""

    def __init__(
        self,
        capacity: int = 38_400,
        state_shape: tuple[int, ...] = (2, 45, 80),
        state_dtype: type = np.uint8,
        action_dim: int = 1,
        seed: int | None = None,
        *,
        prioritized: bool = True,
        alpha: float = 0.6,
        beta: float = 0.4,
        beta_increment: float = 1e-3,
        eps: float = 1e-2,
        human_bonus: float = 1.0,
    ):
        if capacity < 1 or action_dim < 1:
            raise ValueError(f"capacity and action_dim must be >= 1, got {capacity}, {action_dim}")
        if alpha < 0 or eps <= 0 or human_bonus < 0 or beta_increment < 0:
            raise ValueError("need alpha >= 0, eps > 0, human_bonus >= 0, beta_increment >= 0")
        if not 0 <= beta <= 1:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        self.capacity = int(capacity)
        self.state_shape = tuple(int(d) for d in state_shape)
        self.state_dtype = np.dtype(state_dtype)
        self.action_dim = int(action_dim)
        self.prioritized = prioritized
        self.alpha, self.beta, self.beta_increment = alpha, beta, beta_increment
        self.eps, self.human_bonus = eps, human_bonus
        self.rng = np.random.default_rng(seed)

        n, a = self.capacity, (self.action_dim,)
        self._data = {
            "state": np.zeros((n, *self.state_shape), dtype=self.state_dtype),
            "action": np.zeros((n, *a), dtype=np.float32),
            "reward": np.zeros(n, dtype=np.float32),
            "next_state": np.zeros((n, *self.state_shape), dtype=self.state_dtype),
            "done": np.zeros(n, dtype=bool),
            "is_intervention": np.zeros(n, dtype=bool),
            "policy_action": np.zeros((n, *a), dtype=np.float32),
            "guide_action": np.zeros((n, *a), dtype=np.float32),
            "is_labelled": np.zeros(n, dtype=bool),
        }
        self._item_shapes = {k: v.shape[1:] for k, v in self._data.items()}
        self.tree = SumTree(self.capacity)
        self._max_error = 1.0  # largest |td| + eps seen; new transitions get it
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        state,
        action,
        reward,
        next_state,
        done,
        is_intervention,
        policy_action,
        guide_action=None,
        is_labelled=None,
    ) -> None:
        """Store one transition."""
        item = _pack(
            state,
            action,
            reward,
            next_state,
            done,
            is_intervention,
            policy_action,
            guide_action=guide_action,
            is_labelled=is_labelled,
        )
        self._write({k: self._check(k, v, batched=False)[None] for k, v in item.items()})

    def add_batch(
        self,
        state,
        action,
        reward,
        next_state,
        done,
        is_intervention,
        policy_action,
        guide_action=None,
        is_labelled=None,
    ) -> None:
        """Store n transitions at once (arrays with a leading n axis), e.g. a whole episode."""
        batch = _pack(
            state,
            action,
            reward,
            next_state,
            done,
            is_intervention,
            policy_action,
            guide_action=guide_action,
            is_labelled=is_labelled,
        )
        batch = {k: self._check(k, v, batched=True) for k, v in batch.items()}
        lengths = {len(v) for v in batch.values()}
        if len(lengths) != 1:
            sizes = {k: len(v) for k, v in batch.items()}
            raise ValueError(f"add_batch arrays differ in length: {sizes}")
        self._write(batch)

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """Draw a batch (with replacement); adds 'weight' (IS weights) and 'index' to the keys."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if self.prioritized:
            total = self.tree.total
            # One uniform draw inside each of batch_size equal segments of [0, total).
            v = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
            index = self.tree.find(np.minimum(v, np.nextafter(total, 0.0)))
            probs = self.tree.get(index) / total
            weight = (self._size * probs) ** -self.beta
            weight = (weight / weight.max()).astype(np.float32)
            self.beta = min(1.0, self.beta + self.beta_increment)
        else:
            index = self.rng.integers(0, self._size, size=batch_size)
            weight = np.ones(batch_size, dtype=np.float32)
        out = {k: v[index] for k, v in self._data.items()}
        for k in ("done", "is_intervention", "is_labelled"):
            out[k] = out[k].astype(np.float32)
        out["weight"] = weight
        out["index"] = index
        return out

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray) -> None:
        """Set priorities from new TD errors of sampled transitions (no-op when uniform)."""
        index = np.asarray(index, dtype=np.int64).ravel()
        error = np.abs(np.asarray(td_error, dtype=np.float64).ravel())
        if index.shape != error.shape:
            raise ValueError(f"{index.size} indices but {error.size} TD errors")
        if index.size and (index.min() < 0 or index.max() >= self._size):
            raise ValueError(f"index out of range [0, {self._size})")
        if not np.all(np.isfinite(error)):
            raise ValueError("TD errors must be finite")
        if not self.prioritized or index.size == 0:
            return
        error += self.eps
        self._max_error = max(self._max_error, float(error.max()))
        self.tree.update(index, self._priority(error, self._data["is_intervention"][index]))

    def state_dict(self) -> dict:
        """The sampling state, the transitions aside: the sum tree's priorities, ``beta``, the
        largest error seen, the write position and fill, the sampling generator. With the same
        transitions added again in the same order (a resumed run rebuilds them from its
        dataset), :meth:`load_state_dict` makes the buffer sample as this one would have."""
        return {
            "tree": torch.from_numpy(self.tree._tree.copy()),
            "beta": self.beta,
            "max_error": self._max_error,
            "next": self._next,
            "size": self._size,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` over the same transitions, or a ``ValueError`` when the
        buffer holds others (another count, or another write position)."""
        if (state["size"], state["next"]) != (self._size, self._next):
            raise ValueError(
                f"the replay holds {self._size} transitions (next write at {self._next}), its "
                f"saved state {state['size']} (next write at {state['next']}): not the same "
                "transitions"
            )
        tree = state["tree"].numpy()
        if tree.shape != self.tree._tree.shape:
            raise ValueError(
                f"saved priorities for {tree.shape} nodes, not {self.tree._tree.shape}"
            )
        self.tree._tree[:] = tree
        self.beta, self._max_error = float(state["beta"]), float(state["max_error"])
        self.rng.bit_generator.state = state["rng"]

    def _priority(self, error: np.ndarray, is_intervention: np.ndarray) -> np.ndarray:
        return (error + self.human_bonus * is_intervention) ** self.alpha

    def _check(self, key: str, value, batched: bool) -> np.ndarray:
        arr = np.asarray(value)
        want = self._item_shapes[key]
        if key in ("state", "next_state") and arr.dtype != self.state_dtype:
            raise ValueError(f"{key} must be {self.state_dtype}, got {arr.dtype}")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise ValueError(f"{key} must be numeric, got {arr.dtype}")
        if arr.shape[int(batched) :] != want or (batched and arr.ndim == 0):
            shape = ("n", *want) if batched else want
            raise ValueError(f"{key} must have shape {tuple(shape)}, got {arr.shape}")
        return arr.astype(self._data[key].dtype, copy=False)

    def _write(self, batch: dict[str, np.ndarray]) -> None:
        n = len(batch["state"])
        if n == 0:
            return
        if n > self.capacity:  # only the newest capacity transitions would survive anyway
            batch = {k: v[-self.capacity :] for k, v in batch.items()}
            self._next = (self._next + n - self.capacity) % self.capacity
            n = self.capacity
        index = (self._next + np.arange(n)) % self.capacity
        for k, v in batch.items():
            self._data[k][index] = v
        self._next = (self._next + n) % self.capacity
        self._size = min(self._size + n, self.capacity)
        if self.prioritized:
            error = np.full(n, self._max_error)
            self.tree.update(index, self._priority(error, batch["is_intervention"]))
