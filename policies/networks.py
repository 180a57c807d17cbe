"""Actor and critic networks (paper Section III-B, Fig. 1 (A)).

The pixel networks take the policy state as a ``(B, frames, H, W)`` tensor of pixel values in
[0, 255], uint8 or float (it is divided by 255 inside either way); the object-level ones a
``(B, 1 + road_users, 5)`` float tensor (the ego's row, then one row per road user the frames
show, empty rows marked by a negative last column). Each network's ``prepare`` turns a state
into its input and ``forward_prepared`` runs on that, so a learner converts a batch once for
every network that reads it. A ``(B, action_dim)`` action is taken where one is needed. Actions
leave the actors through tanh, in [-1, 1].

Speed notes (2-core CPU; CPU time of one TD3 update at batch 128 on one thread, median of 5
runs): the state is fed to the convolutions in channels-last layout, whose oneDNN kernels make
the update 13% cheaper than the default layout; the twin critics are one module whose grouped
convolutions and batched matrix products compute both in the same kernel calls, exactly two
independent Q networks with no shared weight, 9% cheaper than two separate modules.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from policies.config import OBJECT_COLUMNS, PolicyConfig


def to_pixels(state: torch.Tensor) -> torch.Tensor:
    """uint8 or float pixel values in [0, 255] -> float32 in [0, 1], channels-last."""
    # Stacking the frames along a last axis is a faster route to channels-last than
    # .contiguous(), and stacking the uint8 frames before converting moves a quarter of the bytes.
    # The stack is a new tensor, so the caller's is never scaled in place.
    channels_last = torch.stack(state.unbind(dim=1), dim=-1)
    return channels_last.to(torch.float32).mul_(1.0 / 255.0).permute(0, 3, 1, 2)


class ConvEncoder(nn.Module):
    """The 2-layer convolutional encoder: conv -> ReLU -> conv -> ReLU.

    ``groups`` > 1 stacks that many independent encoders side by side in one module: the first
    convolution's output channels are split between them (they all see the same input) and the
    second convolution is grouped, so member ``g`` only ever sees its own channels.
    """

    def __init__(
        self,
        in_channels: int,
        channels: tuple[int, int],
        kernel_sizes: tuple[int, int],
        strides: tuple[int, int],
        groups: int = 1,
    ) -> None:
        super().__init__()
        first, second = channels
        self.first = nn.Conv2d(in_channels, groups * first, kernel_sizes[0], strides[0])
        self.second = nn.Conv2d(
            groups * first, groups * second, kernel_sizes[1], strides[1], groups=groups
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` float pixels -> ``(B, groups * channels[1], rows, columns)``."""
        return F.relu(self.second(F.relu(self.first(pixels))))


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for index, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        if index:
            layers.append(nn.ReLU())
        layers.append(nn.Linear(fan_in, fan_out))
    return nn.Sequential(*layers)


class TransformerBlock(nn.Module):
    """One Transformer block as written in Eq. 2-4 of the paper.

    ``Q, K, V = F W^q, F W^k, F W^v`` (Eq. 2, the three matrices stored as one ``(D, 3D)``
    projection), ``h`` heads of ``softmax(Q K^T / sqrt(d_k)) V`` concatenated and multiplied by
    ``W^O`` (Eq. 2-3), then ``F_out = MLP(MultiHead) + F_in`` (Eq. 4). Eq. 4 has one residual
    connection, around attention and MLP together, and so has this block. A layer norm is applied
    to the input before the projections (pre-norm): the tokens are unnormalised ReLU conv
    features, and normalising them keeps the attention logits in range while the residual path
    carries the features through unchanged.
    """

    def __init__(self, d_model: int, heads: int, ff_dim: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.mlp = mlp([d_model, ff_dim, d_model])

    def split_heads(self, qkv: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(B, M, 3D)`` projections -> query, key and value, each ``(B, heads, M, d_k)``."""
        batch, count, width = qkv.shape
        return qkv.view(batch, count, 3, self.heads, width // (3 * self.heads)).permute(
            2, 0, 3, 1, 4
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(B, M, D)`` -> ``(B, M, D)``, every token attending to every token."""
        batch, count, width = tokens.shape
        query, key, value = self.split_heads(self.qkv(self.norm(tokens)))
        attended = F.scaled_dot_product_attention(query, key, value)
        return self.mlp(self.out(attended.transpose(1, 2).reshape(batch, count, width))) + tokens

    def forward_masked(self, tokens: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
        """``(B, M, D)`` -> ``(B, M, D)`` with the empty tokens masked out as keys
        (``key_bias``: ``(B, 1, M, 1)``, 0 where a token is present, -inf where not): the
        present tokens' outputs are those of a batch without the empty ones. The attention is
        written out as matrix products, which at a dozen tokens cost less on a CPU than the
        fused kernel, with the scores laid out (keys, queries): a softmax over the second-last
        axis of a dozen keys runs three times faster than over the last (docs/benchmarks.md).
        """
        batch, count, width = tokens.shape
        query, key, value = self.split_heads(self.qkv(self.norm(tokens)))
        scores = key @ query.transpose(-1, -2) * query.shape[-1] ** -0.5 + key_bias
        attended = torch.softmax(scores, dim=-2).transpose(-1, -2) @ value
        attended = attended.transpose(1, 2).reshape(batch, count, width)
        return self.mlp(self.out(attended)) + tokens


class Actor(nn.Module):
    """Shared by both actors: conv encoder, then ``tokens``, then MLP decoder and tanh."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ConvEncoder(
            config.frames,
            (config.conv_channels, config.d_model),
            config.kernel_sizes,
            config.strides,
        )
        self.decoder = mlp([config.tokens * config.d_model, *config.hidden, config.action_dim])
        # Small last layer, as in DDPG: the untrained actor starts near the zero action.
        last = self.decoder[-1]
        nn.init.uniform_(last.weight, -3e-3, 3e-3)
        nn.init.zeros_(last.bias)

    def tokens(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, D, rows, columns)`` conv features -> ``(B, M, D)`` tokens after any mixing."""
        raise NotImplementedError

    @staticmethod
    def prepare(state: torch.Tensor) -> torch.Tensor:
        return to_pixels(state)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """``(B, frames, H, W)`` state in [0, 255] -> ``(B, action_dim)`` actions in [-1, 1]."""
        return self.forward_prepared(self.prepare(state))

    def forward_prepared(self, pixels: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on a state already converted by :meth:`prepare`."""
        tokens = self.tokens(self.encoder(pixels))
        return torch.tanh(self.decoder(tokens.flatten(1)))


class PTAActor(Actor):
    """The paper's Transformer-enabled actor: one token per position of the conv feature map,
    a learned positional encoding, ``layers`` Transformer blocks, then the MLP decoder."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.position = nn.Parameter(torch.zeros(1, config.tokens, config.d_model))
        nn.init.trunc_normal_(self.position, std=0.02)
        self.blocks = nn.Sequential(
            *(
                TransformerBlock(config.d_model, config.heads, config.ff_dim)
                for _ in range(config.layers)
            )
        )

    def tokens(self, features: torch.Tensor) -> torch.Tensor:
        tokens = features.flatten(2).transpose(1, 2)  # (B, M, D), row-major positions
        return self.blocks(tokens + self.position)


class CNNActor(Actor):
    """The BC / vanilla-TD3 baseline actor: the same encoder and decoder, no Transformer."""

    def tokens(self, features: torch.Tensor) -> torch.Tensor:
        return features.flatten(2).transpose(1, 2)


def prepare_objects(state: torch.Tensor) -> torch.Tensor:
    return state.to(torch.float32)


def road_users_in_batch(rows: torch.Tensor) -> int:
    """Road-user rows of ``(B, 1 + N, 5)`` object states up to the last one present anywhere in
    the batch (a row's kind, its last column, is negative where it is empty): the rows after it
    change no network's output, so the object networks leave them out."""
    used = (rows[:, 1:, -1] >= 0).any(dim=0).nonzero()
    return int(used.max()) + 1 if len(used) else 0


class RoadUserEncoder(nn.Module):
    """Object-level state -> one feature vector: the ego's row and each road user's row (with
    the ego's row beside it, so that relative quantities are one linear layer away) embedded as
    tokens, ``layers`` Transformer blocks attending only to present tokens, then a max-pool over
    them. The ego's token is always present, so a scene with no road user in view still has one.
    """

    def __init__(self, d_model: int, heads: int, ff_dim: int, layers: int) -> None:
        super().__init__()
        self.ego = nn.Linear(OBJECT_COLUMNS, d_model)
        self.user = nn.Linear(2 * OBJECT_COLUMNS, d_model)
        self.blocks = nn.ModuleList(TransformerBlock(d_model, heads, ff_dim) for _ in range(layers))

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B, 1 + N, 5)`` -> ``(B, d_model)``: row 0 is the ego's, the others road users
        whose last column (kind) is negative where the row is empty."""
        count = road_users_in_batch(rows)
        ego, users = rows[:, :1], rows[:, 1 : 1 + count]
        beside = torch.cat([users, ego.expand_as(users)], dim=-1)
        ego_present = torch.ones_like(ego[..., 0], dtype=torch.bool)
        present = torch.cat([ego_present, users[..., -1] >= 0], dim=1)
        absent = ~present
        # Padded, not packed: at these sizes the gathers and scatters of packing the present
        # tokens cost more than the empty tokens' arithmetic (docs/benchmarks.md).
        key_bias = torch.zeros_like(rows[:, : 1 + count, 0]).masked_fill(absent, float("-inf"))
        key_bias = key_bias[:, None, :, None]
        tokens = torch.cat([self.ego(ego), self.user(beside)], dim=1)
        for block in self.blocks:
            tokens = block.forward_masked(tokens, key_bias)
        # In place, saving a copy of the tokens: no operation before it saved its output for the
        # backward pass.
        return tokens.masked_fill_(absent[..., None], float("-inf")).amax(dim=1)


class ObjectActor(nn.Module):
    """The Transformer-enabled actor on the object-level state (after PlanT, Renz et al. 2022):
    :class:`RoadUserEncoder`, then the MLP decoder on [pooled tokens, the ego's row] and tanh."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        layers = self.transformer_layers(config)
        self.encoder = RoadUserEncoder(config.d_model, config.heads, config.ff_dim, layers)
        self.decoder = mlp([config.d_model + OBJECT_COLUMNS, *config.hidden, config.action_dim])
        last = self.decoder[-1]
        nn.init.uniform_(last.weight, -3e-3, 3e-3)
        nn.init.zeros_(last.bias)

    prepare = staticmethod(prepare_objects)

    @staticmethod
    def transformer_layers(config: PolicyConfig) -> int:
        return config.layers

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """``(B, 1 + N, 5)`` object-level state -> ``(B, action_dim)`` actions in [-1, 1]."""
        return self.forward_prepared(self.prepare(state))

    def forward_prepared(self, rows: torch.Tensor) -> torch.Tensor:
        features = torch.cat([self.encoder(rows), rows[:, 0]], dim=-1)
        return torch.tanh(self.decoder(features))


class PooledObjectActor(ObjectActor):
    """The object-level baseline, as the CNN actor is the pixel one: :class:`ObjectActor`
    without its Transformer blocks, so each road user's token (its row beside the ego's) is
    embedded alone and the max-pool is all that combines them."""

    @staticmethod
    def transformer_layers(config: PolicyConfig) -> int:
        return 0


ACTORS: dict[str, type[nn.Module]] = {
    "pta": PTAActor,
    "cnn": CNNActor,
    "objects": ObjectActor,
    "pooled": PooledObjectActor,
}


def make_actor(config: PolicyConfig) -> nn.Module:
    """The actor of ``config.kind`` with freshly initialised weights."""
    return ACTORS[config.kind](config)


def make_critic(config: PolicyConfig) -> nn.Module:
    """The twin critics that fit the actor of ``config.kind``, freshly initialised."""
    return ObjectTwinCritic(config) if config.observation == "objects" else TwinCritic(config)


class BatchedLinear(nn.Module):
    """``members`` independent linear layers applied to ``(members, B, fan_in)`` in one bmm.

    Initialised like ``nn.Linear`` (uniform in +-1/sqrt(fan_in)), each member on its own.
    """

    def __init__(self, members: int, fan_in: int, fan_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in)
        self.weight = nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, fan_out).uniform_(-bound, bound))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, inputs, self.weight)


class CriticHeads(nn.Module):
    """The twin critics' MLPs on [features, action]: two independent networks stored as member
    0 and 1 of batched layers, so that both are computed in the same kernel calls."""

    members = 2

    def make_heads(self, features: int) -> None:
        """The MLP layers on [``features`` encoder outputs, action], after the encoders (the
        order their weights are drawn in)."""
        sizes = [features + self.config.action_dim, *self.config.critic_hidden, 1]
        self.layers = nn.ModuleList(
            BatchedLinear(self.members, fan_in, fan_out)
            for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True)
        )

    def head(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(2, B, F)`` features and ``(B, A)`` action -> ``(2, B)`` Q values."""
        action = action.to(features.dtype).expand(self.members, *action.shape)
        hidden = torch.cat([features, action], dim=-1)
        for index, layer in enumerate(self.layers):
            if index:
                hidden = F.relu(hidden)
            hidden = layer(hidden)
        return hidden.squeeze(-1)

    def forward(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Q1(s, a) and Q2(s, a), each ``(B,)``, for a batch of policy states."""
        q1, q2 = self.head(self.features(self.prepare(state)), action)
        return q1, q2


class TwinCritic(CriticHeads):
    """TD3's two critics Q1(s, a) and Q2(s, a) on pixels, each a conv encoder and an MLP on
    [features, action]. The two share no weights; the encoders are grouped convolutions."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ConvEncoder(
            config.frames,
            config.critic_channels,
            config.kernel_sizes,
            config.strides,
            groups=self.members,
        )
        rows, columns = config.feature_map
        self.make_heads(config.critic_channels[1] * rows * columns)

    @staticmethod
    def prepare(state: torch.Tensor) -> torch.Tensor:
        return to_pixels(state)

    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        """:func:`to_pixels` output -> ``(2, B, F)`` conv features of each critic."""
        encoded = self.encoder(pixels)  # (B, 2 * C, rows, columns)
        batch = encoded.shape[0]
        return encoded.reshape(batch, self.members, -1).transpose(0, 1)


class ObjectTwinCritic(CriticHeads):
    """TD3's two critics on the object-level state, each a DeepSets network: every row (a road
    user's beside the ego's; the ego's beside itself) embedded by its own two-layer MLP, the
    present rows max-pooled, then its MLP head on [pooled rows, the ego's row, action].

    No attention: the critic runs three times per update (its target, its step, the actor's
    step) against the actor's twice, and a Transformer critic made the object-level update about
    six times dearer than the actor alone (docs/benchmarks.md). Both critics are members 0 and 1
    of batched layers, on the padded rows (at most 17: cheaper than packing at this size), and
    their hidden layers are layer-normalised (without parameters, so the two share none), as
    RLPD's critics are, which keeps Q on states far from the data in range.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        width = config.d_model
        self.embed = nn.ModuleList(
            [
                BatchedLinear(self.members, 2 * OBJECT_COLUMNS, width),
                BatchedLinear(self.members, width, width),
            ]
        )
        self.make_heads(width + OBJECT_COLUMNS)

    prepare = staticmethod(prepare_objects)

    def features(self, rows: torch.Tensor) -> torch.Tensor:
        """Prepared object-level states ``(B, 1 + N, 5)`` -> ``(2, B, F)`` features."""
        count = 1 + road_users_in_batch(rows)
        rows = rows[:, :count]
        batch = rows.shape[0]
        ego = rows[:, :1]
        tokens = torch.cat([rows, ego.expand_as(rows)], dim=-1).reshape(1, batch * count, -1)
        hidden = self.embed[1](F.relu(self.embed[0](tokens.expand(self.members, -1, -1))))
        absent = (rows[:, :, -1] < 0) & (torch.arange(count, device=rows.device) > 0)
        # In place, as in RoadUserEncoder: baddbmm keeps its inputs, not its output.
        hidden = hidden.view(self.members, batch, count, -1).masked_fill_(
            absent[None, :, :, None], float("-inf")
        )
        pooled = hidden.amax(dim=2)
        return torch.cat([pooled, ego[:, 0].expand(self.members, batch, -1)], dim=-1)

    def head(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(2, B, F)`` features and ``(B, A)`` action -> ``(2, B)`` Q values, each hidden
        layer layer-normalised before its ReLU."""
        action = action.to(features.dtype).expand(self.members, *action.shape)
        hidden = torch.cat([features, action], dim=-1)
        for index, layer in enumerate(self.layers):
            if index:
                hidden = F.relu(F.layer_norm(hidden, hidden.shape[-1:]))
            hidden = layer(hidden)
        return hidden.squeeze(-1)
