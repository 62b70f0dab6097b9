"""Process-wide settings for reproducible and fast torch on CPU; called once by every process that learns."""

from __future__ import annotations

import ctypes
import ctypes.util

import torch
import torch.utils.deterministic

# glibc options of mallopt(3).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def configure_torch(threads: int) -> None:
    """Fix the thread count and use deterministic algorithms, so that one seed gives one run.

    Deterministic mode fills every new tensor with NaN by default, to expose reads of uninitialised memory;
    no op here reads memory it did not write, and the fill costs a fifth of an update, so it is turned off.
    Batches of frames need tensors of tens of megabytes: glibc would map each one fresh from the kernel
    and fault its pages in again on every update, so blocks up to 1 GiB are kept in the heap instead.
    """
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    _keep_large_blocks_in_heap()


def _keep_large_blocks_in_heap() -> None:
    name = ctypes.util.find_library("c")
    if name is None:
        return
    mallopt = getattr(ctypes.CDLL(name), "mallopt", None)
    if mallopt is None:
        return
    mallopt(_M_MMAP_THRESHOLD, 1 << 30)
    mallopt(_M_TRIM_THRESHOLD, 1 << 31)
