"""What the medium sent each player, kept while recording: the coordinator's answer to a
restarted or lagging player (`coordinator/history/I`), served off the main loop.

Only delivered rounds have bytes to keep (a round with nothing for the player is None in
the history, which a player steps on alike); they go to an unlinked temporary file, one
offset and length per (player, round) in memory (12 bytes). Reading one player's history
is one read of the file, so a burst of questions costs the recorder little, and a
question never makes anyone re-read the MCAP.
"""

from __future__ import annotations

import os
import tempfile
import threading

import numpy as np


class History:
    def __init__(self, n: int, rounds: int):
        self._f = tempfile.TemporaryFile(prefix="qnash-history-")
        self._fd = self._f.fileno()
        self._end = 0
        self.offset = np.zeros((n, rounds), dtype=np.int64)
        self.length = np.zeros((n, rounds), dtype=np.int32)  # 0: nothing came
        self._lock = threading.Lock()  # the writer's end pointer against a reader's view

    def add(self, i: int, k: int, data: bytes) -> None:
        """Player i (1-based) was sent `data`, its delivery of round k."""
        with self._lock:
            at, self._end = self._end, self._end + len(data)
        os.pwrite(self._fd, data, at)
        self.offset[i - 1, k], self.length[i - 1, k] = at, len(data)

    def rx(self, i: int, upto: int) -> list[bytes | None]:
        """What player i was sent in rounds 0..upto (None: nothing came)."""
        off, ln = self.offset[i - 1, :upto + 1], self.length[i - 1, :upto + 1]
        sent = np.flatnonzero(ln)
        out: list[bytes | None] = [None] * (upto + 1)
        if sent.size:
            lo = int(off[sent].min())
            blob = os.pread(self._fd, int((off[sent] + ln[sent]).max()) - lo, lo)
            for k, a, b in zip(sent.tolist(), (off[sent] - lo).tolist(),
                               (off[sent] - lo + ln[sent]).tolist()):
                out[k] = blob[a:b]
        return out

    def close(self) -> None:
        self._f.close()
