"""Sequence playback: background decoding + rectification, optional real-time pacing.

`Player.frames()` yields (index, t_ns, left_rect, right_rect) in order. In real-time mode the
frame i is due at wall time (t_i − t_0)/time_scale after start; when the consumer is late,
frames whose successor is already due are dropped (counted in `dropped`). Undecodable or
wrong-size images are skipped, counted in `bad_frames` and logged (the error names the file).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class Player:
    """Plays `seq` (sequences.Sequence) with `rect` (StereoRectification)."""

    def __init__(self, seq: Any, rect: Any, max_frames: int | None = None,
                 realtime: bool = False, time_scale: float = 1.0, prefetch: int = 4,
                 skip_images: Any = None) -> None:
        n = len(seq.cam_t_ns)
        self.n = n if max_frames is None else min(n, max_frames)
        self.seq, self.rect = seq, rect
        self.realtime, self.time_scale = realtime, time_scale
        self.dropped = 0
        self.bad_frames = 0
        self.bad_messages: list[str] = []
        self._q: queue.Queue[Any] = queue.Queue(maxsize=prefetch)
        self._skip_to = 0
        self._stop = threading.Event()
        self.skip_images = skip_images     # index -> True: yield (None, None), load nothing

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            left, right = self.seq.load_stereo(i)
        except (ValueError, OSError) as e:
            self.bad_frames += 1
            msg = f"frame {i}: {e}"
            self.bad_messages.append(msg)
            log.warning("skipping bad frame: %s", msg)
            return None
        return self.rect.remap(left, right)

    def load_now(self, i: int) -> tuple[Any, Any]:
        """Load frame i in the caller's thread ((None, None) if it is bad)."""
        return self._load(i) or (None, None)

    def _producer(self) -> None:
        i = 0
        while i < self.n and not self._stop.is_set():
            i = max(i, self._skip_to)
            if i >= self.n:
                break
            cached = self.skip_images is not None and self.skip_images(i)
            imgs = (None, None) if cached else self._load(i)
            if imgs is not None:
                self._q.put((i, imgs))
            i += 1
        self._q.put(None)

    def frames(self) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
        """Yield (index, t_ns, left, right) (rectified)."""
        t_ns = self.seq.cam_t_ns
        th = threading.Thread(target=self._producer, name="player", daemon=True)
        th.start()
        wall0 = time.monotonic()
        try:
            while True:
                item = self._q.get()
                if item is None:
                    return
                i, (left, right) = item
                if self.realtime:
                    now = time.monotonic() - wall0
                    due = (t_ns[i] - t_ns[0]) * 1e-9 / self.time_scale
                    if due > now:
                        time.sleep(due - now)
                    else:
                        # the newest frame already due: drop everything older than it
                        rel = (t_ns[: self.n] - t_ns[0]) * 1e-9 / self.time_scale
                        latest = int(np.searchsorted(rel, now, "right")) - 1
                        if latest > i:
                            self.dropped += 1
                            self._skip_to = max(self._skip_to, latest)
                            continue
                yield i, int(t_ns[i]), left, right
        finally:
            self._stop.set()
            while th.is_alive():
                try:
                    self._q.get_nowait()
                except queue.Empty:
                    time.sleep(0.001)
