"""The `recorder` node: records the topics it is told into a rosbag2 bag folder (MCAP storage).

```
recorder --ros-args -p topics:=[joint_states,joint_pwm_cmd] -p output:=run1 -p compression:=zstd
```

Messages are taken serialized (CDR bytes, no deserialization) and written as they arrive by
`bags.writer.BagWriter`, so memory stays bounded whatever the length of the run. On SIGINT or
SIGTERM the node first takes every message still waiting in its subscriptions, then closes the
MCAP file and writes metadata.yaml: it loses no message that reached it.

Topic types come from the ROS graph: the node polls until each topic has a publisher, then
subscribes with QoS adapted to the publishers' offers, as rosbag2 does (reliable only if every
publisher is reliable, transient_local only if every publisher offers it). A topic whose type is
given in `types` is subscribed at once (reliable, volatile); when its first publishers appear it
is subscribed again with the adapted QoS if that differs and nothing was received yet, and the
publishers' offered QoS is stored in the bag with its first message.

Parameters (all read-only: the bag's topics, file and compression are fixed once it is open):
`topics` (required), `output` (default rosbag2_<YYYY_MM_DD-HH_MM_SS>), `compression`
(none, zstd, lz4), `types`, `flush_interval` [s] (default 1.0).

What a stalled process can lose: while the whole process is stopped (SIGSTOP, starved of CPU,
its CPU taken by the host) messages wait in the middleware's shared memory, not in Python. The
executable loads config/fastdds_recorder.xml as its Fast DDS profile unless one is set in the
environment (FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE): its
shared-memory port holds `SHM_PORT_QUEUE_CAPACITY` messages instead of 512 and is not dropped
as unhealthy for 10 s instead of 1-2, so what bounds a stall is each writer's own buffer
(doc/nodes.md, recorder, gives the figures). A message the middleware reports lost (a reliable
writer no longer had it when the recorder asked for it again) is counted per topic, logged, and
named in the closing line, so no loss is silent.

What a crash can lose: a chunk of the MCAP file is written when it holds 1 MiB or when its first
message is `flush_interval` seconds old (steady clock), whichever comes first, so a recorder
killed outright (SIGKILL, a crash) leaves every message it received more than about
`flush_interval` before, in complete chunks. The file says so: its Metadata record
`rbf_controller.recorder` holds `flush_interval` and `chunk_size`.

When writing fails (a full disk, EIO, ...) the node stops at once with exit code
`WRITE_FAILED_EXIT_CODE` and one error line (the file, the OS error, how many messages), then
finishes the bag for what its file holds (summary and metadata.yaml, if the disk lets them; see
bags.writer) and says in one more line what it could finish.

Times: log_time is the node's clock at receipt, so with `use_sim_time:=true` the bag carries sim
time, as `ros2 bag record --use-sim-time`. publish_time is the middleware's source timestamp
when the node runs on system time, and log_time under sim time (one time base per file).
"""

from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from rbf_controller.bags.writer import (
    COMPRESSIONS,
    DEFAULT_FLUSH_INTERVAL,
    BagWriteFailed,
    BagWriter,
    BagWriterError,
    check_compression,
    check_flush_interval,
)
from rbf_controller.bags.rosbag2_format import QosOffer, default_bag_name, serialize_offered_qos_profiles, split_type_name
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from rbf_controller.ros.environment import FASTDDS_PROFILE_VARIABLES, use_default_fastdds_profile
from rbf_controller.ros.parameters import Param, declare_parameters
from rbf_controller.ros.rclpy_internals import take
from rbf_controller.ros.runner import FastPath, StartupError, run

NODE_NAME = "recorder"
DISCOVERY_PERIOD = 0.1  # [s] between looks at the graph for topics that have no publisher yet
DRAIN_TIME_LIMIT = 5.0  # [s] longest time spent taking queued messages at shutdown
# [messages] most taken from one topic per executor callback, so other callbacks still run
MAX_BATCH = 256
# [s] longest period of the check for a chunk to finish by age; at most a tenth of flush_interval,
# at least MIN_FLUSH_CHECK_PERIOD (a shorter timer would keep a plain executor busy)
FLUSH_CHECK_PERIOD = 0.05
MIN_FLUSH_CHECK_PERIOD = 0.001
WRITE_FAILED_EXIT_CODE = 3  # the bag could not be written: it holds less than was received
TRANSPORT_PROFILE = "fastdds_recorder.xml"  # in config/: the executable's Fast DDS profile (see the file)
SHM_PORT_QUEUE_CAPACITY = 8192  # [messages] its shared-memory port, as the file sets it (Fast DDS: 512)
LOSS_LOG_INTERVAL = 5.0  # [s] at most one line per topic this often about messages lost in transport

# All read-only: the bag's topics, file and compression are fixed once it is open.
RECORDER_PARAMETERS = tuple(Param(name, default, description, read_only=True) for name, default, description in (
    ("topics", Parameter.Type.STRING_ARRAY,
     "Topics to record (required). Relative names resolve in this node's namespace (joint_states → /joint_states)."),
    ("output", "",  # the node's default: rosbag2_<date-time> when it starts
     "Bag folder to create; it must not exist or be empty. Default: rosbag2_<date-time>, as ros2 bag record."),
    ("compression", "none", f"Chunk compression inside the MCAP file: {', '.join(COMPRESSIONS)}."),
    ("types", Parameter.Type.STRING_ARRAY,
     "Message types (pkg/msg/Type) parallel to topics, for topics that have no publisher yet; '' for a topic "
     "whose type is to be found from the graph."),
    ("flush_interval", DEFAULT_FLUSH_INTERVAL,
     "Longest time [s, steady clock] a received message waits in memory before its chunk is written to the "
     "file: what a killed recorder can lose. > 0; shorter means smaller chunks (less compression, more index)."),
))


@dataclass(frozen=True)
class RecorderConfig:
    """What the recorder records and how: `topics` as given (at least one), `types` ('' or
    pkg/msg/Type per topic; empty: all from the graph), the bag folder `output`, `compression`
    (one of COMPRESSIONS, its package installed) and `flush_interval` [s] > 0."""

    topics: tuple[str, ...]
    output: str
    compression: str
    types: tuple[str, ...]
    flush_interval: float

    def __post_init__(self) -> None:
        if not self.topics:
            raise ConfigError("parameter topics is required: give the topics to record, e.g. -p topics:=[joint_states]")
        object.__setattr__(self, "topics", tuple(self.topics))
        object.__setattr__(self, "types", tuple(self.types or ()))
        if self.types and len(self.types) != len(self.topics):
            raise ConfigError(f"parameter types has {len(self.types)} entries but topics has {len(self.topics)}; "
                              "give one type per topic ('' to find it from the graph)")
        try:
            check_compression(self.compression)
        except ValueError as error:
            raise ConfigError(f"parameter compression: {error}") from None
        try:
            object.__setattr__(self, "flush_interval", check_flush_interval(self.flush_interval))
        except ValueError as error:
            raise ConfigError(f"parameter {error}") from None
        if not self.output:
            raise ConfigError("parameter output: the bag folder name is empty")


def declare_recorder_parameters(node) -> RecorderConfig:
    """Declare `RECORDER_PARAMETERS` on `node`; its config (ConfigError naming what is refused)."""
    values, defaults = {}, {"output": default_bag_name(datetime.now())}
    for param in RECORDER_PARAMETERS:
        try:
            values.update(declare_parameters(node, [param], defaults))
        except ConfigError as error:
            if param.default is not Parameter.Type.STRING_ARRAY:
                raise
            reason = str(error).removeprefix(f"parameter {param.name}: ")
            raise ConfigError(f"parameter {param.name} must be a list of strings, e.g. {param.name}:=[a,b]; "
                              f"{reason}") from None
    return RecorderConfig(**values)


def qos_offer_from_profile(profile: QoSProfile) -> QosOffer:
    """An offered QoS profile from the ROS graph, with rosbag2's policy names."""
    return QosOffer(
        history=profile.history.short_key,
        depth=int(profile.depth),
        reliability=profile.reliability.short_key,
        durability=profile.durability.short_key,
        deadline_ns=profile.deadline.nanoseconds,
        lifespan_ns=profile.lifespan.nanoseconds,
        liveliness=profile.liveliness.short_key,
        liveliness_lease_duration_ns=profile.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def publisher_offers(publishers) -> list[QosOffer]:
    """The offered QoS of `publishers` (TopicEndpointInfo from the graph)."""
    return [qos_offer_from_profile(info.qos_profile) for info in publishers]


def graph_type_hash(publishers) -> str | None:
    """The RIHS01 type hash the publishers report (what rosbag2 stores), None if they report none
    or disagree (the bag writer then reads it from the installed type description)."""
    hashes = {str(info.topic_type_hash) for info in publishers}
    if len(hashes) == 1 and (only := hashes.pop()).startswith("RIHS01_"):
        return only
    return None


def adapted_subscription_qos(offers: list[QosOffer]) -> QoSProfile:
    """The QoS to request from publishers offering `offers`, as rosbag2's adapt_request_to_offers.

    Reliable only if all publishers are reliable (a reliable request does not match a best-effort
    offer), transient_local only if all offer it (else volatile, which matches every offer).
    With no offer known: reliable and volatile, what most publishers offer.

    History is keep-all rather than keep-last: a keep-last queue of 1000 lost 776 of 3001
    messages of a 20 kHz burst here (2 CPUs, the Python side briefly behind), keep-all lost none
    of 200 000. The middleware then holds what Python has not taken yet, up to its resource
    limits (Fast DDS: the recorder stayed under 80 MB with three publishers flooding it), and
    reliable keep-all publishers are slowed down instead of losing messages; keep-last publishers
    are never blocked by it.
    """
    all_reliable = all(offer.reliability == "reliable" for offer in offers)
    all_transient_local = bool(offers) and all(offer.durability == "transient_local" for offer in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        reliability=ReliabilityPolicy.RELIABLE if all_reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if all_transient_local else DurabilityPolicy.VOLATILE,
    )


def import_message_type(type_name: str):
    """The Python class of message type `pkg/msg/Type`; StartupError if it is not installed."""
    try:
        package, namespace, name = split_type_name(type_name)
    except ValueError as error:
        raise StartupError(str(error)) from None
    try:
        module = importlib.import_module(f"{package}.{namespace}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise StartupError(
            f"message type {type_name} is not installed (no Python class {package}.{namespace}.{name})"
        ) from None


class _TopicRecording:
    """One recorded topic: its subscription and its bag channel."""

    def __init__(self, name: str, type_name: str | None):
        self.name = name
        self.type_name = type_name
        self.subscription = None
        self.channel_id: int | None = None  # registered in the bag once the offers are known
        self.count = 0
        self.lost = 0  # messages the middleware reported lost before they reached this subscription
        self.loss_logged_at = -LOSS_LOG_INTERVAL  # [s, monotonic] when the last loss line was logged
        self.qos_adapted = False  # subscribed with QoS adapted to publishers' offers
        self.given_up = False  # its type cannot be imported: not retried
        self.multiple_types_reported = False

    @property
    def waiting_for_publisher(self) -> bool:
        """No subscription yet, or one made by the given type before any publisher was seen."""
        return not self.given_up and (self.subscription is None or not self.qos_adapted)


class Recorder(Node):
    """Records `topics` into the bag folder `output` until it is shut down.

    `node_options` go to rclpy's Node (context, namespace, parameter_overrides, ...), so the node
    can also run inside another process, e.g. a test's.
    """

    def __init__(self, **node_options):
        super().__init__(NODE_NAME, **node_options)
        self.config = config = declare_recorder_parameters(self)
        self._recordings = self._check_topics(config.topics, config.types)
        # Message classes are needed for the type support even when taking raw bytes: import
        # the given types now, so a wrong name is refused at start-up.
        self._message_classes = {
            r.type_name: import_message_type(r.type_name) for r in self._recordings if r.type_name
        }
        try:
            # Absolute, so every log line names the file wherever the node was started.
            self._bag = BagWriter(Path(config.output).absolute(), compression=config.compression,
                                  flush_interval=config.flush_interval)
        except BagWriterError as error:
            raise StartupError(str(error)) from None
        self._stopped = False
        self.done = False  # set when writing fails: ros.runner then shuts the node down
        self.exit_code = 0  # what ros.runner returns: WRITE_FAILED_EXIT_CODE once writing failed
        self._received = 0  # messages taken from the subscriptions

        self.get_logger().info(
            f"recording {', '.join(r.name for r in self._recordings)} into {self._bag.folder.resolve()} "
            f"(compression {config.compression}, written at least every {config.flush_interval:g} s; "
            f"{transport_profile_note(os.environ)})"
        )
        for recording in self._recordings:
            if recording.type_name:
                # No publisher known yet: what most publishers offer. Adapted by _discover when
                # the first publishers appear; the offers go into the bag with the first message.
                self._subscribe(recording, adapted_subscription_qos([]))
        self._matched: set[str] = set()
        # Graph polling runs on the steady clock: under use_sim_time the node clock stands still
        # until /clock arrives, and a lock-step clock only starts once the recorder is ready.
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._match_timer = self.create_timer(DISCOVERY_PERIOD, self._report_matches, clock=self._steady_clock)
        # Ends a chunk by age when no message comes to do it; a chunk due before the next check
        # is ended now, so no message waits longer than flush_interval (plus a callback's delay).
        self._flush_check_period = min(FLUSH_CHECK_PERIOD, max(MIN_FLUSH_CHECK_PERIOD, config.flush_interval / 10))
        self._flush_timer = self.create_timer(self._flush_check_period, self._flush_if_due,
                                              clock=self._steady_clock)
        self._discovery_timer = None
        if any(r.waiting_for_publisher for r in self._recordings):
            self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._discover, clock=self._steady_clock)
            self._discover()

    def fast_path(self) -> FastPath:
        """Wait on the recorded topics alone; discovery, /clock and parameters are housekeeping."""
        return FastPath(lambda: [r.subscription for r in self._recordings if r.subscription is not None])

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic (topics registered in the bag)."""
        return {topic.name: topic.message_count for topic in self._bag.topics}

    def _check_topics(self, topics, types) -> list[_TopicRecording]:
        """One recording per topic, by resolved name; StartupError for a bad or repeated name."""
        recordings: dict[str, _TopicRecording] = {}
        for index, topic in enumerate(topics):
            try:
                resolved = self.resolve_topic_name(topic)
            except RuntimeError as error:  # rcl's reason, then ", at <source file>"
                reason = str(error).removeprefix("failed to resolve name: ").split(", at ")[0]
                raise StartupError(f"parameter topics: {topic!r} is not a valid topic name: {reason}") from None
            if resolved in recordings:
                raise StartupError(f"parameter topics: {resolved} is given twice")
            type_name = types[index] if types else ""
            if type_name:
                try:
                    package, namespace, short_name = split_type_name(type_name)
                except ValueError as error:
                    raise StartupError(f"parameter types: {error}") from None
                type_name = f"{package}/{namespace}/{short_name}"
            recordings[resolved] = _TopicRecording(resolved, type_name or None)
        return list(recordings.values())

    # -- subscriptions --------------------------------------------------------------------


    def _report_matches(self) -> None:
        """Log, once per topic, when its subscription is matched with a publisher: whoever starts
        the publishers' data flow (a lock-step trial) can wait for this line."""
        for recording in self._recordings:
            subscription = recording.subscription
            if recording.name in self._matched or subscription is None:
                continue
            count = subscription.get_publisher_count()
            if count:
                self._matched.add(recording.name)
                self.get_logger().info(f"{count} publisher(s) matched on {recording.name}")
        if len(self._matched) == len(self._recordings):
            self.destroy_timer(self._match_timer)

    def _discover(self) -> None:
        """Look at the graph for the topics still waiting for a publisher; stop once none is."""
        for recording in self._recordings:
            if not recording.waiting_for_publisher:
                continue
            publishers = self.get_publishers_info_by_topic(recording.name)
            if not publishers:
                continue
            types = sorted({info.topic_type for info in publishers})
            if len(types) > 1:
                # rosbag2 skips such a topic too: the bag can hold one type per topic.
                if not recording.multiple_types_reported:
                    self.get_logger().error(
                        f"{recording.name} is published with several types ({', '.join(types)}); "
                        "not recording it until only one is left"
                    )
                    recording.multiple_types_reported = True
                continue
            if recording.subscription is None:
                self._subscribe_discovered(recording, types[0], publishers)
            else:
                self._adapt_given_subscription(recording, types[0], publishers)
        if self._discovery_timer is not None and not any(r.waiting_for_publisher for r in self._recordings):
            self.destroy_timer(self._discovery_timer)
            self._discovery_timer = None

    def _subscribe_discovered(self, recording: _TopicRecording, type_name: str, publishers) -> None:
        recording.type_name = type_name
        try:
            if type_name not in self._message_classes:
                self._message_classes[type_name] = import_message_type(type_name)
        except StartupError as error:
            self.get_logger().error(f"cannot record {recording.name}: {error}")
            recording.given_up = True
            return
        self._add_channel(recording, publishers)
        self._subscribe(recording, adapted_subscription_qos(publisher_offers(publishers)))
        recording.qos_adapted = True

    def _adapt_given_subscription(self, recording: _TopicRecording, type_name: str, publishers) -> None:
        """The first publishers of a topic subscribed by its given type have appeared: if they
        need another QoS (best effort, or transient local for their earlier messages) and
        nothing was received yet, subscribe again with it."""
        recording.qos_adapted = True
        if type_name != recording.type_name:
            self.get_logger().error(
                f"{recording.name} is published as {type_name}, not {recording.type_name} as given in "
                "parameter types: nothing will be recorded from it"
            )
            return
        wanted = adapted_subscription_qos(publisher_offers(publishers))
        current = recording.subscription.qos_profile
        if (wanted.reliability, wanted.durability) == (current.reliability, current.durability):
            return
        self._take_queued(recording, MAX_BATCH)  # anything from compatible publishers first
        if recording.count > 0:
            return  # it works as it is; subscribing again would replay latched messages twice
        self.destroy_subscription(recording.subscription)
        self._subscribe(recording, wanted)

    def _subscribe(self, recording: _TopicRecording, qos: QoSProfile) -> None:
        """Subscribe to `recording` with `qos`, taking serialized messages."""

        def on_message(data: bytes, info: dict) -> None:
            self._record(recording, data, info)
            # The executor costs far more per callback than recording a message does; taking
            # what else is queued on this topic here keeps up with bursts (see _take_queued).
            self._take_queued(recording, MAX_BATCH - 1)

        recording.subscription = self.create_subscription(
            self._message_classes[recording.type_name], recording.name, on_message, qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(message_lost=lambda status: self._on_lost(recording, status)),
        )
        self.get_logger().info(
            f"subscribed to {recording.name} ({recording.type_name}, {qos.reliability.short_key}, "
            f"{qos.durability.short_key}, {qos.history.short_key})"
        )

    def _on_lost(self, recording: _TopicRecording, status) -> None:
        """The middleware gave up on messages of `recording` (QoSMessageLostInfo): a reliable
        writer no longer had them when this subscription asked for them again, or a best-effort
        one's never arrived. Counted, and said at most every LOSS_LOG_INTERVAL per topic."""
        recording.lost += status.total_count_change
        now = time.monotonic()
        if now - recording.loss_logged_at >= LOSS_LOG_INTERVAL:
            recording.loss_logged_at = now
            self.get_logger().warning(
                f"{recording.name}: {status.total_count_change} message(s) lost in transport before reaching "
                f"the recorder ({recording.lost} so far): its process was stopped or starved for longer than "
                "the publishers' buffers last (doc/nodes.md, recorder)")

    def _add_channel(self, recording: _TopicRecording, publishers) -> None:
        """Put the topic in the bag, with what its `publishers` (graph endpoint infos) offer."""
        recording.channel_id = self._bag.add_topic(
            recording.name, recording.type_name, serialize_offered_qos_profiles(publisher_offers(publishers)),
            type_description_hash=graph_type_hash(publishers),
        )
        definition = self._bag.definitions.get(recording.type_name)
        if definition is not None and definition.encoding != "ros2msg":
            self.get_logger().warning(
                f"no .msg definition of {definition.missing or recording.type_name} found; the bag "
                f"stores schema encoding {definition.encoding!r} for {recording.type_name}"
            )

    def _record(self, recording: _TopicRecording, data: bytes, info: dict) -> None:
        if self._bag.closed or self.done:
            return
        self._received += 1
        clock = self.get_clock()
        log_time_ns = clock.now().nanoseconds
        # The source timestamp is wall-clock time: under sim time it would mix two time bases.
        source_ns = info.get("source_timestamp") if info else None
        publish_time_ns = int(source_ns) if source_ns and not clock.ros_time_is_active else log_time_ns
        try:
            if recording.channel_id is None:
                # Subscribed before any publisher was known: the one that sent this is now.
                self._add_channel(recording, self.get_publishers_info_by_topic(recording.name))
            recording.count += 1
            self._bag.write(recording.channel_id, data, log_time_ns, publish_time_ns, sequence=recording.count)
        except (OSError, BagWriterError) as error:
            self._stop_on_write_error(error)

    def _flush_if_due(self) -> None:
        if self._bag.closed or self.done:
            return
        try:
            self._bag.flush_if_due(ahead=self._flush_check_period)
        except (OSError, BagWriterError) as error:
            self._stop_on_write_error(error)

    def _stop_on_write_error(self, error: Exception) -> None:
        """Writing failed: say so in one line, stop taking messages, exit non-zero."""
        # BagWriteFailed names the file; anything else (a bug, a closed bag) is named here.
        reason = str(error) if isinstance(error, BagWriteFailed) else f"cannot write to {self._bag.mcap_path}: {error}"
        self.get_logger().error(f"{reason}; stopped after {self._received} messages, "
                                f"{self._bag.messages_in_file} of them in the file")
        self.exit_code = WRITE_FAILED_EXIT_CODE
        self.done = True

    # -- taking messages and stopping -----------------------------------------------------

    def _take_queued(self, recording: _TopicRecording, limit: int) -> int:
        """Take and record up to `limit` messages waiting in `recording`'s subscription.

        Returns how many were taken; fewer than `limit` means the queue is empty. This is what
        the executor does for one message (rclpy's Executor._take_subscription), repeated.
        """
        subscription = recording.subscription
        taken_count = 0
        while taken_count < limit and not self._bag.closed and not self.done:
            taken = take(subscription)
            if taken is None:
                break
            data, info = taken
            self._record(recording, data, info)
            taken_count += 1
        return taken_count

    def _drain(self) -> int:
        """Take every message already waiting in the subscriptions; returns how many.

        Taken directly from each subscription until it has none left: an executor's spin_once
        runs one callback of any kind and cannot tell "queue empty" from "ran something else".
        Bounded by DRAIN_TIME_LIMIT in case publishers keep sending.
        """
        deadline = time.monotonic() + DRAIN_TIME_LIMIT
        drained = 0
        pending = [r for r in self._recordings if r.subscription is not None]
        while pending and time.monotonic() < deadline:
            still_pending = []
            for recording in pending:
                taken = self._take_queued(recording, MAX_BATCH)
                drained += taken
                if taken == MAX_BATCH:
                    still_pending.append(recording)
            pending = still_pending
        return drained

    def shutdown(self) -> None:
        """Record what is still queued, then finish the MCAP file and write metadata.yaml.

        After a write error nothing more is taken; the bag is finished for what its file holds.
        """
        if self._stopped:
            return
        self._stopped = True
        for timer in (self._discovery_timer, self._flush_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._discovery_timer = self._flush_timer = None
        drained = self._drain() if not self._bag.closed and not self.done else 0
        try:
            if not self.done:
                for recording in self._recordings:
                    if recording.subscription is not None and recording.channel_id is None:
                        # Subscribed by its given type, never published: in the bag with 0
                        # messages, as rosbag2 lists every topic it subscribed to.
                        self._add_channel(recording, self.get_publishers_info_by_topic(recording.name))
        except (OSError, BagWriterError) as error:
            self._stop_on_write_error(error)  # and the bag is still finished, below
        try:
            metadata = self._bag.close()
        except BagWriteFailed as failed:
            self._report_unfinished(failed)
            return
        except (OSError, BagWriterError) as error:
            self.get_logger().error(f"cannot finish {self._bag.mcap_path}: {error}")
            self.exit_code = WRITE_FAILED_EXIT_CODE
            return
        counts = ", ".join(
            f"{topic['topic_metadata']['name']}: {topic['message_count']}"
            for topic in metadata["topics_with_message_count"]
        )
        not_seen = [r.name for r in self._recordings if r.subscription is None]
        lost = [f"{r.name}: {r.lost}" for r in self._recordings if r.lost]
        line = (f"recorded {metadata['message_count']} messages ({counts or 'no topic had a publisher'}; "
                f"{drained} taken from the queues at stop) into {self._bag.folder.resolve()}"
                + (f"; no publisher ever seen on {', '.join(not_seen)}" if not_seen else ""))
        if lost:
            self.get_logger().warning(f"{line}; lost in transport, never received: {', '.join(lost)}")
        else:
            self.get_logger().info(line)

    def _report_unfinished(self, failed: BagWriteFailed) -> None:
        """One line on what is left of a bag whose writing failed (at close or before)."""
        if not self.done and self._bag.failure is not None:  # the last chunk failed, at close
            self._stop_on_write_error(self._bag.failure)
        self.exit_code = WRITE_FAILED_EXIT_CODE
        ending = {"summary": "with its summary", "bare": "without summary (no room for it)",
                  "none": "after its last complete chunk, without summary or footer"}[failed.ending]
        # failed's message begins with the write error already logged; the rest is news
        first_error = str(self._bag.failure) if self._bag.failure is not None else ""
        later = str(failed).removeprefix(first_error).removeprefix("; ")
        self.get_logger().error(
            f"bag {self._bag.folder.resolve()} is incomplete: {failed.kept} messages kept, the file ends {ending}, "
            + ("metadata.yaml written" if failed.metadata_written else "no metadata.yaml")
            + (f" ({later})" if later else "")
        )


def use_transport_profile(environ) -> None:
    """Make config/fastdds_recorder.xml Fast DDS's profile in `environ` (os.environ: before the
    first participant is created) unless one of FASTDDS_PROFILE_VARIABLES names one already."""
    use_default_fastdds_profile(environ, str(config_file(TRANSPORT_PROFILE)))


def transport_profile_note(environ) -> str:
    """What the recording line says of the Fast DDS profile in `environ`."""
    profile = next((environ[name] for name in FASTDDS_PROFILE_VARIABLES if environ.get(name)), None)
    if profile is None:
        return "Fast DDS defaults: a 512-message shared-memory port"
    if Path(profile).name == TRANSPORT_PROFILE:
        return f"Fast DDS profile {TRANSPORT_PROFILE}: a {SHM_PORT_QUEUE_CAPACITY}-message shared-memory port"
    return f"the Fast DDS profile {profile} from the environment, not {TRANSPORT_PROFILE}"


def main(argv: list[str] | None = None) -> int:
    use_transport_profile(os.environ)
    return run(NODE_NAME, Recorder, argv, hot_loop_gc=False)


if __name__ == "__main__":
    raise SystemExit(main())
