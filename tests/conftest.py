import os

# Before anything imports SDL or huggingface_hub: no display, and no Hub access from tests.
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
