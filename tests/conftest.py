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
