"""The lockstep state log (``states.bin``): the simulator writes it, the
ground station's analysis and the tests read it.

A magic line, one JSON header line, then one float64 record per step:
t, then per vehicle x[12] (docs/model.md) and the applied input u[4].
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import BinaryIO

import numpy as np

LOG_MAGIC = b"HFSTATE1\n"


class StateLog:
    """Every step's time and every vehicle's state and input, float64,
    appended and flushed as it goes (a killed run keeps what it wrote)."""

    def __init__(self, path: str | Path, sysids: tuple[int, ...], meta: dict) -> None:
        self.path = Path(path)
        self._f: BinaryIO = self.path.open("wb")
        header = json.dumps({"sysids": list(sysids), "fields": "t, then per vehicle x[12] u[4]", **meta})
        self._f.write(LOG_MAGIC + header.encode() + b"\n")
        self._n = len(sysids)

    def write(self, t: float, rows: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """One step: its time, then each vehicle's (state x[12], input u[4])."""
        rec = np.empty(1 + 16 * self._n)
        rec[0] = t
        for k, (x, u) in enumerate(rows):
            rec[1 + 16 * k : 13 + 16 * k] = x
            rec[13 + 16 * k : 17 + 16 * k] = u
        self._f.write(rec.tobytes())

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_state_log(path: str | Path) -> tuple[dict, np.ndarray]:
    """(header, records (steps, 1 + 16 n)) of a state log."""
    data = Path(path).read_bytes()
    if not data.startswith(LOG_MAGIC):
        raise ValueError(f"{path}: not a heliform state log")
    end = data.index(b"\n", len(LOG_MAGIC))
    header = json.loads(data[len(LOG_MAGIC) : end])
    width = 1 + 16 * len(header["sysids"])
    body = data[end + 1 :]
    n = len(body) // (8 * width)
    return header, np.frombuffer(body[: n * width * 8], dtype=np.float64).reshape(n, width)
