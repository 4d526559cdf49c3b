"""core/allocator.py: freed heap memory kept for reuse."""

from __future__ import annotations

import platform
import sys

import pytest
import torch

from spherevlad_ros.core.allocator import retain_freed_memory


def test_retain_freed_memory_is_idempotent_and_harmless() -> None:
    first = retain_freed_memory()
    assert retain_freed_memory() == first
    assert first is (platform.libc_ver()[0] == "glibc")
    for n in (6_000_000, 20_000_000):  # 24 and 80 MB: from the heap, above glibc's largest mmap threshold too
        x = torch.randn(n)
        assert torch.isfinite(x.clone().sum())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")
def test_trim_threshold_is_clamped_to_an_int() -> None:
    assert retain_freed_memory(trim_threshold=1 << 40) in (True, False)
    assert retain_freed_memory(trim_threshold=-5) in (True, False)
