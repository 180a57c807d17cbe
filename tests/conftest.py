import os

# Before anything imports SDL or huggingface_hub: no display, and no Hub access from tests.
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


import pytest  # noqa: E402  (after the environment above)
import torch  # noqa: E402


@pytest.fixture
def one_thread():
    """Tiny batches gain nothing from a second thread, and two OpenMP threads stall badly when
    another process holds one of this machine's two cores (tests run beside recordings)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class ReplayActor(torch.nn.Module):
    """Drives recorded actions and keeps the states a policy is shown (``config``: the policy
    config the agent reads its observation from; none - frames)."""

    def __init__(self, actions, config=None):
        super().__init__()
        self.actions, self.states = iter(actions), []
        if config is not None:
            self.config = config

    def forward(self, state):
        self.states.append(state.numpy()[0].copy())
        return torch.from_numpy(next(self.actions))[None]


@pytest.fixture
def replay_actor():
    """:class:`ReplayActor`, for tests that drive a recorded episode again."""
    return ReplayActor


@pytest.fixture(scope="session")
def overtake_perception(tmp_path_factory):
    """A perception model fitted for real on a few driven overtaking episodes: its folder and
    the stage's summary."""
    from pipeline.perception import PerceptionStageConfig, train_perception

    out = tmp_path_factory.mktemp("perception") / "overtake"
    torch.manual_seed(0)
    summary = train_perception(
        PerceptionStageConfig(
            scenario="overtake", out=str(out), episodes=4, steps=300, threads=1, progress=False
        )
    )
    return out, summary
