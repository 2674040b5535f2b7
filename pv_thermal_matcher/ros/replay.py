"""Publish a recorded bag onto its topics with the original timing (``ros2 bag play`` here).

Messages are published as the serialized CDR stored in the bag (rclpy publishes bytes), so the
subscriber sees byte for byte what was recorded. Timing follows the bag's log times scaled by
``rate``; ``start_offset_s`` skips the bag's beginning; ``loop`` repeats; topics can be selected
and remapped; ``/clock`` (rosgraph_msgs/Clock) can be published for nodes with use_sim_time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.errors import BagError
from ..io import encode
from . import convert

_NS = 1_000_000_000


@dataclass(frozen=True)
class RawMessage:
    """One bag message: topic, type, log time (ns) and its CDR bytes."""

    topic: str
    typename: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True)
class ReplayOptions:
    """What to play and how (see replay_bag --help)."""

    rate: float = 1.0
    start_offset_s: float = 0.0
    loop: bool = False
    topics: tuple[str, ...] = ()  # empty: all
    remap: dict[str, str] = field(default_factory=dict)
    clock: bool = False
    clock_hz: float = 100.0
    wait_for_subscribers_s: float = 0.0  # wait until every publisher is matched (or timeout)
    reliable: bool = True  # publishers' reliability (reliable also serves best-effort readers)
    depth: int = 100
    duration_s: float = 0.0  # play only this much bag time after the start offset; 0: all
    preload: bool = False  # read the whole bag into memory first (exact timing at high rates)

    def __post_init__(self) -> None:
        if not self.rate > 0:
            msg = f'rate must be > 0, got {self.rate}'
            raise BagError(msg)
        if self.start_offset_s < 0 or self.duration_s < 0 or self.clock_hz <= 0 \
                or self.depth < 1:
            msg = 'start offset and duration must be >= 0, clock rate > 0 and depth >= 1'
            raise BagError(msg)


def iter_bag_raw(path: str | Path, topics: Iterable[str] = ()) -> Iterator[RawMessage]:
    """Messages of a ROS 2 MCAP bag (a .mcap file or a rosbag2 folder) in log-time order, read
    with io.bags and serialized back to CDR (the same bytes a recorder stored)."""
    from ..io.bags import iter_bag

    for m in iter_bag(path, topics=tuple(topics) or None):
        try:
            data = encode.serialize(m.message, m.msgtype)
        except KeyError:
            msg = f'{path}: cannot replay {m.topic}: message type {m.msgtype} is not known'
            raise BagError(msg) from None
        yield RawMessage(m.topic, m.msgtype, m.log_time_ns, data)


class BagReplayer(Node):
    """A node that plays one bag (read with io.bags)."""

    def __init__(self, bag: str | Path, options: ReplayOptions | None = None, *,
                 node_name: str = 'replay_bag', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.bag = Path(bag)
        self.options = options or ReplayOptions()
        o = self.options
        self._qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=o.depth,
                               reliability=ReliabilityPolicy.RELIABLE if o.reliable
                               else ReliabilityPolicy.BEST_EFFORT,
                               durability=DurabilityPolicy.VOLATILE)
        self._pubs: dict[tuple[str, str], Any] = {}
        self._clock_pub = None
        if o.clock:
            from rosgraph_msgs.msg import Clock

            self._clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.published = 0
        self._topics: dict[str, str] | None = None
        self._preloaded: list[RawMessage] | None = None
        #: Called after each publish with the message and the monotonic time (s) it was sent.
        self.on_publish: Callable[[RawMessage, float], None] | None = None

    def topics(self) -> dict[str, str]:
        """Topic -> type of what will be played (the bag's summary, selection applied)."""
        if self._topics is None:
            from ..io.bags import bag_topics

            self._topics = {t: ty for t, ty in bag_topics(self.bag).items()
                            if not self.options.topics or t in self.options.topics}
        return self._topics

    def _publisher(self, topic: str, typename: str) -> Any:
        key = (topic, typename)
        pub = self._pubs.get(key)
        if pub is None:
            out_topic = self.options.remap.get(topic, topic)
            pub = self.create_publisher(convert.message_class(typename), out_topic, self._qos)
            self._pubs[key] = pub
        return pub

    def prepare(self) -> list[str]:
        """Create every publisher up front (one pass over the bag's topics) and wait for them to
        be matched; returns the topics that still have no subscriber."""
        for topic, typename in self.topics().items():
            self._publisher(topic, typename)
        deadline = time.monotonic() + self.options.wait_for_subscribers_s
        while True:
            unmatched = [p.topic_name for p in self._pubs.values()
                         if p.get_subscription_count() == 0]
            if not unmatched or time.monotonic() >= deadline:
                return unmatched
            time.sleep(0.02)

    def _publish_clock(self, bag_time_ns: int) -> None:
        if self._clock_pub is None:
            return
        from rosgraph_msgs.msg import Clock

        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_time_ns), _NS)
        self._clock_pub.publish(msg)

    def play(self, should_continue: Callable[[], bool] = lambda: True) -> int:
        """Play (looping if asked) until the bag ends or ``should_continue()`` is False."""
        o = self.options
        while True:
            self._play_once(should_continue)
            if not o.loop or not should_continue():
                return self.published

    def _play_once(self, should_continue: Callable[[], bool]) -> None:
        o = self.options
        first_ns = None
        wall0 = 0.0
        next_clock = 0.0
        if o.preload and self._preloaded is None:
            self._preloaded = list(iter_bag_raw(self.bag, o.topics))
        messages = self._preloaded if o.preload else iter_bag_raw(self.bag, o.topics)
        for m in messages:
            if not should_continue():
                return
            if first_ns is None:
                first_ns = m.log_time_ns + int(o.start_offset_s * _NS)
                wall0 = time.monotonic()
            if m.log_time_ns < first_ns:
                continue
            if o.duration_s and m.log_time_ns > first_ns + o.duration_s * _NS:
                return
            target = wall0 + (m.log_time_ns - first_ns) / _NS / o.rate
            while True:
                now = time.monotonic()
                if self._clock_pub is not None and now >= next_clock:
                    bag_now = first_ns + int((now - wall0) * o.rate * _NS)
                    self._publish_clock(min(bag_now, m.log_time_ns))
                    next_clock = now + 1.0 / o.clock_hz
                if now >= target:
                    break
                wait = target - now
                if self._clock_pub is not None:
                    wait = min(wait, max(0.0, next_clock - now))
                time.sleep(min(wait, 0.1))
            self._publisher(m.topic, m.typename).publish(m.data)
            self.published += 1
            if self.on_publish is not None:
                self.on_publish(m, time.monotonic())
