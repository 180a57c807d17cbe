"""Process settings that make CPU training faster; call them from a program's ``main``."""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
"""glibc ``mallopt`` parameter: free memory at the heap top above this is returned to the OS."""
M_MMAP_THRESHOLD = -3
"""glibc ``mallopt`` parameter: allocations above this get their own ``mmap``, freed at once."""


def keep_freed_memory(largest_allocation: int = 32 << 20, trim: int = 256 << 20) -> bool:
    """Let glibc reuse freed memory instead of handing it back to the kernel; process-wide.

    PyTorch has no caching allocator on the CPU: each TD3 update allocates and frees about
    12 MB of batch-sized tensors, which glibc returns to the kernel and page-faults back in
    (about 3,100 page faults per update at batch 128 measured here, 7 after this call), which
    costs about 10% of the update rate. Returns False where the C library is not glibc.
    """
    library = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(library).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, largest_allocation)) and bool(
        mallopt(M_TRIM_THRESHOLD, trim)
    )
