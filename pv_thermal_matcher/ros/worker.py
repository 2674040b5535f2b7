"""The node's pipeline worker: a thread fed through a bounded drop-oldest queue.

Subscription callbacks only decode, synchronise and :meth:`PipelineWorker.submit`; they never
wait for the pipeline. When the pipeline falls behind, the oldest waiting frame is dropped and
counted (the newest image is the most useful one to a live operator). No rclpy here: the node
passes the callbacks that publish.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..core.types import Frame, FrameResult


@dataclass(frozen=True)
class WorkItem:
    """A frame waiting for the pipeline: when its image was received (monotonic ns) and how many
    frames were waiting when it was queued."""

    frame: Frame
    received_ns: int
    queue_length: int


ResultCallback = Callable[[WorkItem, 'FrameResult | None', 'BaseException | None'], None]


class PipelineWorker:
    """Runs ``process(frame)`` on one thread; reports each result (or exception) to ``on_result``
    from that thread. ``on_drop(item)`` is called (from the submitting thread) for every frame
    pushed out of the full queue."""

    def __init__(self, process: Callable[[Frame], FrameResult], on_result: ResultCallback, *,
                 queue_size: int, on_drop: Callable[[WorkItem], None] | None = None) -> None:
        self._process = process
        self._on_result = on_result
        self._on_drop = on_drop
        self._queue: collections.deque[WorkItem] = collections.deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._stopping = False
        self._busy = False
        self.dropped = 0
        self.processed = 0
        self._thread = threading.Thread(target=self._run, name='pipeline_worker', daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def queue_length(self) -> int:
        with self._cond:
            return len(self._queue)

    def submit(self, frame: Frame, received_ns: int | None = None) -> None:
        """Queue a frame; never blocks. Drops (and reports) the oldest frame when full."""
        dropped = None
        with self._cond:
            item = WorkItem(frame, time.monotonic_ns() if received_ns is None else received_ns,
                            len(self._queue))
            if len(self._queue) >= self._queue_size:
                dropped = self._queue.popleft()
                self.dropped += 1
            self._queue.append(item)
            self._cond.notify()
        if dropped is not None and self._on_drop is not None:
            self._on_drop(dropped)

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until the queue is empty and nothing is being processed; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, 0.05))
        return True

    def stop(self, *, drain: bool, timeout_s: float = 600.0) -> None:
        """Stop the thread, after processing what is queued when ``drain``."""
        if drain and self._thread.is_alive():
            self.wait_idle(timeout_s)
        with self._cond:
            self._stopping = True
            if not drain:
                self._queue.clear()
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    return
                item = self._queue.popleft()
                self._busy = True
            try:
                try:
                    result = self._process(item.frame)
                except Exception as exc:  # noqa: BLE001 - a frame's failure must not stop the node
                    self._on_result(item, None, exc)
                else:
                    self.processed += 1
                    self._on_result(item, result, None)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
