"""Policy networks and checkpoints: shapes, the Transformer block against Eq. 2-4, BC, save/load."""

import json

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from policies import (
    CheckpointError,
    CNNActor,
    PolicyConfig,
    PTAActor,
    TwinCritic,
    load_policy,
    load_training_state,
    make_actor,
    save_pretrained,
)
from policies.config import OBJECT_COLUMNS
from policies.networks import RoadUserEncoder, TransformerBlock, to_pixels

pytestmark = pytest.mark.usefixtures("one_thread")


def states(count: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (count, 2, 45, 80), dtype=torch.uint8, generator=generator)


def test_config_validation_names_the_problem():
    with pytest.raises(ValueError, match="divisible by heads"):
        PolicyConfig(d_model=30)
    with pytest.raises(ValueError, match="kind"):
        PolicyConfig(kind="rnn")
    with pytest.raises(ValueError, match="scenario"):
        PolicyConfig(scenario="")
    with pytest.raises(ValueError, match="leave no output"):
        PolicyConfig(kernel_sizes=(40, 8), strides=(4, 4))
    with pytest.raises(ValueError, match="unknown PolicyConfig fields"):
        PolicyConfig.from_dict({"kind": "pta", "dropout": 0.1})


def test_config_survives_json():
    config = PolicyConfig(kind="cnn", scenario="left_turn", hidden=(32, 16))
    assert PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


@pytest.mark.parametrize("kind, cls", [("pta", PTAActor), ("cnn", CNNActor)])
def test_actors_map_states_to_bounded_actions(kind, cls):
    torch.manual_seed(0)
    actor = make_actor(PolicyConfig(kind=kind, action_dim=2))
    assert isinstance(actor, cls)
    state = states(5)
    action = actor(state)
    assert action.shape == (5, 2) and action.abs().max() <= 1.0
    # Float pixel values in [0, 255] mean the same as uint8 ones.
    torch.testing.assert_close(actor(state.float()), action)


def test_pta_tokens_are_the_conv_feature_map_positions():
    config = PolicyConfig()
    actor = make_actor(config)
    rows, columns = config.feature_map
    features = actor.encoder(to_pixels(states(2)))
    assert features.shape == (2, config.d_model, rows, columns)
    assert actor.position.shape == (1, rows * columns, config.d_model) == (1, config.tokens, 32)
    assert config.tokens == 28


def test_transformer_block_follows_eq_2_to_4():
    torch.manual_seed(0)
    block = TransformerBlock(d_model=8, heads=4, ff_dim=16)
    tokens = torch.randn(3, 5, 8)
    normed = block.norm(tokens)
    w_q, w_k, w_v = block.qkv.weight.split(8)
    b_q, b_k, b_v = block.qkv.bias.split(8)
    q, k, v = normed @ w_q.T + b_q, normed @ w_k.T + b_k, normed @ w_v.T + b_v  # Eq. 2
    heads = []
    for head in range(4):  # Eq. 3 per head, d_k = 2
        part = slice(2 * head, 2 * head + 2)
        weights = torch.softmax(q[..., part] @ k[..., part].transpose(1, 2) / 2**0.5, dim=-1)
        heads.append(weights @ v[..., part])
    multi_head = block.out(torch.cat(heads, dim=-1))  # concat(head_1..h) W^O
    expected = block.mlp(multi_head) + tokens  # Eq. 4
    torch.testing.assert_close(block(tokens), expected)


def test_road_users_are_encoded_from_the_present_rows_alone():
    torch.manual_seed(0)
    encoder = RoadUserEncoder(d_model=16, heads=4, ff_dim=32, layers=2)
    rows = torch.randn(5, 1 + 6, OBJECT_COLUMNS)
    rows[..., -1] = rows[..., -1].abs()
    for sample, absent in enumerate([[], [1], [2, 3, 5], [1, 2, 3, 4, 5, 6], [6]]):
        rows[sample, absent, -1] = -1.0  # empty rows, also between present ones
    present = rows[:, :, -1] >= 0
    present[:, 0] = True  # the ego's row
    ego, users = rows[:, :1], rows[:, 1:]
    tokens = torch.cat(
        [encoder.ego(ego), encoder.user(torch.cat([users, ego.expand_as(users)], -1))], 1
    )
    for block in encoder.blocks:  # Eq. 2-4 on the padded tokens, empty keys masked out
        query, key, value = block.split_heads(block.qkv(block.norm(tokens)))
        mask = present[:, None, None, :]
        attended = F.scaled_dot_product_attention(query, key, value, attn_mask=mask)
        tokens = block.mlp(block.out(attended.transpose(1, 2).reshape(5, 7, 16))) + tokens
    expected = tokens.masked_fill(~present[..., None], float("-inf")).amax(dim=1)
    torch.testing.assert_close(encoder(rows), expected)
    other = rows.clone()
    other[~present] = torch.randn(int((~present).sum()), OBJECT_COLUMNS).abs().neg()
    longer = torch.cat([rows, torch.full((5, 3, OBJECT_COLUMNS), -1.0)], dim=1)
    torch.testing.assert_close(encoder(other), expected)
    torch.testing.assert_close(encoder(longer), expected)


def test_twin_critics_share_no_weights():
    torch.manual_seed(0)
    config = PolicyConfig()
    critic = TwinCritic(config)
    q1, q2 = critic(states(4), torch.zeros(4, 1))
    assert q1.shape == q2.shape == (4,) and not torch.equal(q1, q2)
    q1.sum().backward()
    first, second = config.critic_channels
    # Member 1's slice of every layer gets no gradient from Q1.
    assert critic.encoder.first.weight.grad[first:].abs().max() == 0
    assert critic.encoder.second.weight.grad[second:].abs().max() == 0
    assert critic.encoder.first.weight.grad[:first].abs().max() > 0
    for layer in critic.layers:
        assert layer.weight.grad[1].abs().max() == 0 and layer.weight.grad[0].abs().max() > 0


def test_behaviour_cloning_lowers_the_loss():
    torch.manual_seed(0)
    actor = make_actor(PolicyConfig())
    state, target = states(16), torch.linspace(-0.8, 0.8, 16)[:, None]
    optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        loss = F.mse_loss(actor(state), target)  # Eq. 5
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()  # Eq. 6
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]


@pytest.mark.parametrize("kind", ["pta", "cnn"])
def test_save_load_round_trip_gives_identical_actions(tmp_path, kind):
    torch.manual_seed(0)
    actor = make_actor(PolicyConfig(kind=kind, scenario="left_turn"))
    extra = {"step": 7, "critic": TwinCritic(actor.config).state_dict()}
    folder = save_pretrained(actor, tmp_path / "policy", training_state=extra)
    assert sorted(p.name for p in folder.iterdir()) == [
        "config.json",
        "model.safetensors",
        "training_state.pt",
    ]
    loaded = load_policy(folder, scenario="left_turn", action_dim=1)
    assert type(loaded) is type(actor) and loaded.config == actor.config
    state = states(6)
    with torch.inference_mode():
        assert torch.equal(loaded(state), actor(state))
    assert load_policy(str(folder), kind=kind).config == actor.config
    other = "cnn" if kind == "pta" else "pta"
    with pytest.raises(CheckpointError, match=f"not a {other} one"):
        load_policy(folder, kind=other)
    resumed = load_training_state(folder)
    assert resumed["step"] == 7
    for name, value in extra["critic"].items():
        assert torch.equal(resumed["critic"][name], value)


def test_saving_again_without_training_state_drops_the_old_one(tmp_path):
    actor = make_actor(PolicyConfig())
    save_pretrained(actor, tmp_path, training_state={"step": 1})
    save_pretrained(actor, tmp_path)
    assert load_training_state(tmp_path) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]


@pytest.fixture
def saved(tmp_path):
    return save_pretrained(make_actor(PolicyConfig(scenario="overtake")), tmp_path / "ckpt")


def edit_config(folder, **changes):
    path = folder / "config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def test_wrong_scenario_or_action_size_is_refused(saved):
    with pytest.raises(CheckpointError, match=r"scenario 'overtake', not 'left_turn'") as error:
        load_policy(saved, scenario="left_turn")
    assert str(saved) in str(error.value)
    with pytest.raises(CheckpointError, match="action_dim 1, not 2"):
        load_policy(saved, action_dim=2)


def test_corrupt_or_missing_weights_are_refused(saved):
    weights = saved / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="model.safetensors is corrupt"):
        load_policy(saved)
    weights.unlink()
    with pytest.raises(CheckpointError, match="model.safetensors is missing"):
        load_policy(saved)


def test_weights_that_do_not_fit_the_config_are_refused(saved):
    tensors = load_file(saved / "model.safetensors")
    del tensors["position"]
    save_file(tensors, saved / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"(?s)does not fit its config.*position"):
        load_policy(saved)
    edit_config(saved, d_model=64)
    with pytest.raises(CheckpointError, match=r"(?s)does not fit its config.*size mismatch"):
        load_policy(saved)


def test_bad_configs_are_refused(saved, tmp_path):
    edit_config(saved, kind="rnn")
    with pytest.raises(CheckpointError, match="invalid policy config.*kind"):
        load_policy(saved)
    edit_config(saved, format="something-else")
    with pytest.raises(CheckpointError, match="format marker"):
        load_policy(saved)
    (saved / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not readable JSON"):
        load_policy(saved)
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="config.json is missing"):
        load_policy(tmp_path)


def test_unknown_hub_repo_is_a_checkpoint_error(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # "someone/policy" must not exist as a local path
    with pytest.raises(CheckpointError, match="could not fetch 'someone/policy' from the Hub"):
        load_policy("someone/policy")


def test_to_pixels_leaves_a_float_state_as_it_was():
    from policies.networks import to_pixels

    state = torch.full((1, 2, 45, 80), 255.0)
    pixels = to_pixels(state)
    assert torch.all(state == 255.0) and torch.allclose(pixels, torch.ones_like(pixels))
