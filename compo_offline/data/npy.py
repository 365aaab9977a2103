"""Write a `.npy` array block by block, into a file or a zip member, never holding it whole.

Used by the memory-mapped cache and the `.npz` export: the header is written first (the shape is
known up front), then the rows as they come.
"""

from __future__ import annotations

from typing import IO

import numpy as np


class NpyStream:
    """A `.npy` of a fixed `shape` and `dtype`, filled by `write(block)` calls in row order."""

    def __init__(self, file: IO[bytes], dtype: np.dtype | type, shape: tuple[int, ...]) -> None:
        self._file = file
        self.dtype = np.dtype(dtype)
        self.shape = shape
        self._rows = 0
        header = {
            "descr": np.lib.format.dtype_to_descr(self.dtype),
            "fortran_order": False,
            "shape": shape,
        }
        np.lib.format.write_array_header_1_0(file, header)

    def write(self, block: np.ndarray) -> None:
        """Append rows; their trailing shape must match."""
        if block.shape[1:] != self.shape[1:]:
            raise ValueError(f"block of shape {block.shape} does not fit {self.shape}")
        if self._rows + len(block) > self.shape[0]:
            raise ValueError(f"more than the {self.shape[0]} rows announced")
        self._file.write(np.ascontiguousarray(block, dtype=self.dtype).data)
        self._rows += len(block)

    def finish(self) -> None:
        """Check that every announced row was written."""
        if self._rows != self.shape[0]:
            raise ValueError(f"wrote {self._rows} of the {self.shape[0]} rows announced")
