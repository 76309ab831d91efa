"""Batch sizes for parallel episodes: equal batches of one compiled shape."""
from __future__ import annotations


def even_batches(n: int, max_size: int, multiple: int = 1) -> tuple[int, int]:
  """Splits n parallel episodes into ceil(n / max_size) equal batches (one compiled shape).

  Returns (batch size, padded total): the batch size is rounded up to a multiple of
  ``multiple`` (e.g. the device count), so 1200 with max_size 1024 gives (600, 1200), not 2 x 1024
  with 848 padded; max_size <= 0 or >= n gives one batch of n (rounded up).
  """
  max_size = n if max_size <= 0 else min(max_size, n)
  size = -(-n // -(-n // max(1, max_size)))
  size = max(multiple, -(-size // multiple) * multiple)
  return size, -(-n // size) * size
