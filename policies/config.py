"""The policy network's shape: what a checkpoint's ``config.json`` stores (paper Section III-B).

The paper fixes the structure (2-layer conv encoder, Transformer with h = 4 heads, MLP decoder)
and the input (two 80x45 grayscale frames) but not the layer sizes. The defaults are chosen for
speed on a 2-core CPU, where TD3 time grows with the token count (mostly through attention) and
width: a 5x5/5 then 3x3/2 convolution turns the frames into a 4x7 feature map, M = 28 tokens of
width D_f = 32 (one per spatial position), covering the full height and 75 of the 80 columns.
CPU time per TD3 update (batch 128, one thread): 28 ms; with 50 tokens 42 ms, with width 64
37 ms, with critics of 32 instead of 16 second-layer channels 31 ms.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

KINDS = ("pta", "cnn", "objects", "pooled")
"""pta: conv encoder -> Transformer -> MLP decoder (the paper's actor); cnn: no Transformer;
objects: the Transformer over one token per road user the frames show (an object-level state);
pooled: the same road-user tokens max-pooled without a Transformer (objects' cnn)."""
OBJECT_KINDS = ("objects", "pooled")
"""The kinds whose state is the object-level state, not frames."""

OBJECT_COLUMNS = 5
"""Columns of each row of the object-level state (the ego's row, then one per road user)."""

OBJECT_ACTOR = {"d_model": 32, "layers": 1, "ff_dim": 64, "hidden": (128,)}
"""The object-level kinds' defaults where they differ from the pixel actors': one Transformer
block of width 32 over at most 17 tokens. Width 64 (and an MLP of 128) cloned the left turn no
better (50 validation episodes: 42% against 54% at width 32) at twice the cost of a TD3 update;
one block cloned and fine-tuned the left turn as well as two over three seeds each, and the
actor's passes are most of a TD3 update: with the pooling's fills in place, the learner bench's
objects row makes 126.8 updates/s on two threads against 88.6 before (two blocks;
docs/experiments.md, 2026-12-22)."""


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """Length of one side of a valid (unpadded) convolution's output."""
    return (size - kernel) // stride + 1


@dataclass
class PolicyConfig:
    kind: str = "pta"
    """pta (Transformer-enabled actor), cnn (the same encoder and decoder, no Transformer) or
    objects (a Transformer over road-user tokens: the object-level state) or pooled (those tokens
    max-pooled, no Transformer)."""
    scenario: str = "overtake"
    """Scenario the policy drives - overtake (action = steering) or left_turn (action = pedal).
    A label checked against the simulator by the pipeline, not here: policies know no simulator."""
    action_dim: int = 1
    """Size of the action vector, every entry in [-1, 1]."""
    frames: int = 2
    """Grayscale frames in the state s_t = [x_{t-1}, x_t]."""
    height: int = 45
    """Frame height in pixels."""
    width: int = 80
    """Frame width in pixels."""
    conv_channels: int = 8
    """Output channels of the first convolution."""
    kernel_sizes: tuple[int, int] = (5, 3)
    """Kernel sizes of the two convolutions."""
    strides: tuple[int, int] = (5, 2)
    """Strides of the two convolutions."""
    d_model: int = 32
    """Token width D_f - output channels of the second convolution, kept through the Transformer."""
    heads: int = 4
    """Attention heads h (the paper's 4)."""
    layers: int = 1
    """Transformer blocks (Eq. 2-4) stacked."""
    ff_dim: int = 64
    """Hidden width of the MLP inside each Transformer block (Eq. 4)."""
    hidden: tuple[int, ...] = (64,)
    """Hidden layer widths of the MLP decoder that maps the tokens to the action."""
    critic_channels: tuple[int, int] = (8, 16)
    """Output channels of each critic's two convolutions (same kernels and strides as the actor)."""
    critic_hidden: tuple[int, ...] = (64,)
    """Hidden layer widths of each critic's MLP on [conv features, action]."""
    road_users: int = 16
    """Road-user rows of the object-level state (objects kind only; the ego's row comes first)."""

    def __post_init__(self) -> None:
        # Lists come back from JSON; tuples keep the config hashable and comparable.
        for name in ("kernel_sizes", "strides", "hidden", "critic_channels", "critic_hidden"):
            setattr(self, name, tuple(getattr(self, name)))
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {list(KINDS)}, got {self.kind!r}")
        if not self.scenario or not isinstance(self.scenario, str):
            raise ValueError(f"scenario must name a scenario, got {self.scenario!r}")
        positive = ["action_dim", "frames", "height", "width", "conv_channels", "d_model"]
        positive += ["heads", "layers", "ff_dim", "road_users"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("kernel_sizes", "strides", "critic_channels"):
            value = getattr(self, name)
            if len(value) != 2 or min(value) < 1:
                raise ValueError(f"{name} must be two positive integers, got {value}")
        for name in ("hidden", "critic_hidden"):
            if any(width < 1 for width in getattr(self, name)):
                raise ValueError(f"{name} must hold positive widths, got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        if min(self.feature_map) < 1:
            raise ValueError(
                f"kernels {self.kernel_sizes} with strides {self.strides} leave no output for a "
                f"{self.height}x{self.width} frame"
            )

    @property
    def observation(self) -> str:
        """What the policy state is made of: frames (pixels) or objects (road-user rows)."""
        return "objects" if self.kind in OBJECT_KINDS else "frames"

    @property
    def state_shape(self) -> tuple[int, ...]:
        """One policy state's shape: (frames, H, W) uint8 or (1 + road_users, 5) float32."""
        if self.observation == "objects":
            return (1 + self.road_users, OBJECT_COLUMNS)
        return (self.frames, self.height, self.width)

    @property
    def feature_map(self) -> tuple[int, int]:
        """(rows, columns) of the second convolution's output: one token per position."""
        rows, columns = self.height, self.width
        for kernel, stride in zip(self.kernel_sizes, self.strides, strict=True):
            rows = conv_output_size(rows, kernel, stride)
            columns = conv_output_size(columns, kernel, stride)
        return rows, columns

    @property
    def tokens(self) -> int:
        """Number of tokens M fed to the Transformer."""
        rows, columns = self.feature_map
        return rows * columns

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError`` naming them."""
        known = {field.name for field in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields {unknown}")
        return cls(**values)
