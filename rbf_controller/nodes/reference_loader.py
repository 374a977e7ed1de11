"""Decode and check reference trajectories off the control thread; switch to them at a step.

Why: rclpy deserializing a 31,000-point JointTrajectory (62 s at 500 Hz) takes ≈0.4 s, and
converting it ≈90 ms more, on the control thread: the controller's commands stopped for 330 ms.
Here the reference subscription is raw (the callback gets the CDR bytes), `submit` hands them to
one background thread, which decodes them with `trajectory_cdr` (1.2 ms for 31,000 points, 14 ms
for 300,000) and checks them for the controlled joints, and the control thread picks the
finished result up with one `take()` per step (56 ns when nothing is ready). So a reference
changes between two steps, never inside one.

    loader = ReferenceLoader(joints)            # in the node's constructor
    loader.submit(payload)                      # in the raw `reference` callback
    result = loader.take()                      # at the start of each step (control thread)
    if result is not None and result.trajectory is not None:
        loader.retire(old_trajectory)           # freed on the loader's thread, not in the step
    loader.close()                              # at shutdown

The GIL. The control thread wakes up every 2 ms and then needs the GIL; while another thread
holds it, it waits until that thread releases it, or, if it runs Python, until the
interpreter's switch interval (5 ms by default) forces a switch. The worker's decoding is a few
numpy calls on whole arrays, which release the GIL. What holds it for long is cut into chunks of
≈0.5 ms with a 50 µs sleep between them (GIL_YIELD_SECONDS; `time.sleep(0)` was not enough: the
worker often took the GIL back before the waiting thread woke up): building SampledTrajectory's
bisect list (`tolist()` of 300,000 times: 13 ms in one C call), freeing such a list (3 ms), and
the per-point loop of messages whose points differ in length (Python throughout; freeing its
31,000 small arrays was 10 ms). Measured with a thread ticking every 2 ms on absolute deadlines
(`benchmarks/reference_switch.py`, 2 cores, load average 0.9; the largest interval between two
wake-ups, 2.00 ms being no delay at all; the idle ticker's worst was 2.0-3.5 ms):

    while loading                   switch interval 5 ms    0.5 ms      (worst of 12 loads)
    31,000 points                   2.97 ms                 2.02 ms
    300,000 points                  2.32 ms                 3.44 ms
    31,000 points, per-point loop   6.08 ms                 3.69 ms
    300,000 points, nothing chunked ≈11 ms                  ≈10 ms
    rclpy deserialize_message of 31,000 points on a thread: 22.7 ms

Under load from other processes (load average 1.5-2.5) every figure grows, the idle ticker's
too; the per-point loop then gave 4-15 ms at either interval, 0.5 ms being a little better
(median 3.9 against 4.4 ms over 12 loads each). So the usual (strided) case needs nothing more,
and the per-point loop, pure Python, is helped by a lower switch interval: the controller
process should call `sys.setswitchinterval(RECOMMENDED_SWITCH_INTERVAL)` (0.5 ms). It only acts
while two threads want the GIL at once, i.e. while a reference is decoded; the decode took ≈2 %
longer with it.

Memory (600 s at 500 Hz, 300,000 points, one joint): the payload is 16.8 MB; loading it raises
the peak resident memory by 28 MiB more (tracemalloc: 28 MiB peak, 21 MiB kept, of which 12 MiB
are the bisect list's Python ints), against +356 MiB for rclpy's path. The loader keeps no
payload once its result is made.

No rclpy import: the worker thread never touches ROS, so it cannot race rclpy's executor.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import NamedTuple

from rbf_controller.core.inputs import InputBounds, InputRejected, JointSelector, SampledTrajectory
from rbf_controller.wire.trajectory_cdr import (
    CHUNK_POINTS, LOOP_CHUNK_POINTS, MalformedTrajectory, decode_trajectory, empty_in_chunks, sampled_trajectory,
)

GIL_YIELD_SECONDS = 50e-6  # the worker's sleep between chunks of work [s] (why: module docstring)
RECOMMENDED_SWITCH_INTERVAL = 0.0005  # [s] for sys.setswitchinterval in the controller process
MAX_QUEUED_REJECTIONS = 16  # untaken rejections kept (older ones are dropped, and counted)


class LoadedReference(NamedTuple):
    """A finished reference: either `trajectory` (valid) or `rejection` (refused), never both.

    stamp_ns       header.stamp [ns]; 0: unstamped (also when the payload was not decodable)
    point_count    points in the message (0 when it was not decodable)
    payload_size   [bytes]
    decode_seconds wall time of decoding and checking on the loader's thread [s]
    bounds         the InputBounds the trajectory was checked against (None: none)
    Rejection reasons are those of core.inputs (empty_reference, missing_joint, duplicate_joint,
    length_mismatch, non_finite, out_of_range, unordered), plus `malformed` (not a JointTrajectory
    payload) and `decoder_error` (a bug in the decoder: the message holds the traceback).
    """

    trajectory: SampledTrajectory | None
    rejection: InputRejected | None
    stamp_ns: int
    point_count: int
    payload_size: int
    decode_seconds: float
    bounds: InputBounds | None = None


def _references(value: object) -> int:
    return sys.getrefcount(value)


class _Closed(Exception):
    """Raised inside the worker's pause when close() was called mid-decode."""


class ReferenceLoader:
    """Decodes serialized JointTrajectory payloads on one background thread.

    joints    the controlled joints, as for JointSelector
    bounds    InputBounds the references must stay inside (None: only finite); assign
              `loader.bounds` to change them: a result tells which bounds it was checked with
    on_ready  optional, called on the loader's thread after each result is queued (keep it
              cheap and thread-safe: set an Event, trigger a guard condition); take() works
              without it

    The newest payload wins: one still waiting to be decoded is replaced by a newer one
    (counted in `superseded`). A decode that has started finishes and its result is queued.
    Queued results are handed out oldest first, one per take(); a finished trajectory discards
    older untaken trajectories (they would be replaced before any step used them), while
    rejections stay queued to be counted (at most MAX_QUEUED_REJECTIONS; `dropped` counts more).
    """

    def __init__(self, joints: Sequence[str], bounds: InputBounds | None = None,
                 on_ready: Callable[[], None] | None = None) -> None:
        # Used by the worker thread only (its cache is not thread-safe); `bounds` is one
        # attribute, replaced whole, so the worker reads either the old or the new one.
        self._selector = JointSelector(joints, bounds)
        self._on_ready = on_ready
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: bytes | None = None
        self._retired: collections.deque[SampledTrajectory] = collections.deque()
        self._results: collections.deque[LoadedReference] = collections.deque()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.superseded = 0  # payloads replaced by a newer one before their decoding started
        self.dropped = 0  # results discarded untaken (rejections beyond MAX_QUEUED_REJECTIONS)

    @property
    def bounds(self) -> InputBounds | None:
        return self._selector.bounds

    @bounds.setter
    def bounds(self, bounds: InputBounds | None) -> None:
        self._selector.bounds = bounds

    # -- the subscription's side ----------------------------------------------------------------

    def submit(self, payload: bytes) -> None:
        """Queue a serialized JointTrajectory for decoding; returns at once. Ignored after close()."""
        with self._lock:
            if self._closed:
                return
            if self._pending is not None:
                self.superseded += 1
            self._pending = payload
            self._start_thread()
            self._wake.notify()

    def _start_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="reference-loader", daemon=True)
            self._thread.start()

    # -- the control thread's side --------------------------------------------------------------

    def take(self) -> LoadedReference | None:
        """The oldest finished result not taken yet, or None (the usual case: one truth test)."""
        if not self._results:
            return None
        with self._lock:
            return self._results.popleft() if self._results else None

    def retire(self, trajectory: SampledTrajectory | None) -> None:
        """Hand over a trajectory the control thread no longer uses, to be freed on the loader's
        thread: freeing the bisect list of a 300,000-point trajectory holds the GIL for ≈3 ms
        (300,000 ints), so replacing `self._trajectory` on the control thread would stall that
        step. Here it is emptied in chunks, and only if the loader holds the last reference
        (otherwise it is just dropped). Ignored after close()."""
        if trajectory is None:
            return
        with self._lock:
            if self._closed:
                return
            self._retired.append(trajectory)
            self._start_thread()
            self._wake.notify()

    def close(self, timeout: float | None = 2.0) -> bool:
        """Stop the thread (a decode in progress is abandoned at its next chunk) and join it;
        True if it has ended. Idempotent."""
        with self._lock:
            self._closed = True
            self._pending = None
            self._retired.clear()
            self._wake.notify()
            thread = self._thread
        if thread is None:
            return True
        thread.join(timeout)
        return not thread.is_alive()

    # -- the loader's thread --------------------------------------------------------------------

    def _pause(self) -> None:
        if self._closed:
            raise _Closed
        # Releases the GIL for long enough that a control thread waiting for it wakes up and
        # takes it now, instead of after the interpreter's switch interval.
        time.sleep(GIL_YIELD_SECONDS)

    def _run(self) -> None:
        probe = object()
        sole_owner = _references(probe)  # what it counts for an object held by one local variable only
        del probe
        while True:
            with self._wake:
                while self._pending is None and not self._retired and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                if self._pending is None:
                    retired = self._retired.popleft()
                else:
                    payload, self._pending, retired = self._pending, None, None
            if retired is not None:
                try:
                    if _references(retired) == sole_owner:
                        self._empty_lists(retired)
                except _Closed:
                    return
                del retired
                continue
            try:
                result = self._load(payload)
            except _Closed:
                return
            del payload  # the result is all that is kept
            with self._lock:
                if self._closed:
                    return
                discarded = self._queue(result)
            del result
            if self._on_ready is not None:
                self._on_ready()
            try:
                while discarded:  # freed here, outside the lock, which take() needs
                    stale = discarded.pop()
                    if _references(stale) == sole_owner:
                        self._empty_lists(stale)
                    del stale
            except _Closed:
                return

    def _empty_lists(self, trajectory: SampledTrajectory) -> None:
        for value in vars(trajectory).values():
            if isinstance(value, list):
                empty_in_chunks(value, CHUNK_POINTS, self._pause)

    def _queue(self, result: LoadedReference) -> list[SampledTrajectory]:
        """Queue `result` (under the lock); returns the untaken trajectories it replaces."""
        discarded = []
        if result.trajectory is not None:
            discarded = [r.trajectory for r in self._results if r.trajectory is not None]
            kept = [r for r in self._results if r.trajectory is None]
            self._results.clear()
            self._results.extend(kept)
            del kept
        self._results.append(result)
        rejections = [r for r in self._results if r.trajectory is None]
        for stale in rejections[:max(0, len(rejections) - MAX_QUEUED_REJECTIONS)]:
            self._results.remove(stale)
            self.dropped += 1
        return discarded

    def _load(self, payload: bytes) -> LoadedReference:
        started = time.perf_counter()
        stamp_ns = point_count = 0
        bounds = self._selector.bounds  # read before the check: if they change meanwhile, the node checks again
        try:
            decoded = decode_trajectory(payload, self._pause)
            stamp_ns, point_count = decoded.stamp_ns, decoded.point_count
            try:
                trajectory = sampled_trajectory(decoded, self._selector, self._pause)
                rejection = None
            finally:
                for values in decoded:  # ragged fields are lists of one array per point
                    if isinstance(values, list):
                        empty_in_chunks(values, 8 * LOOP_CHUNK_POINTS, self._pause)
                del decoded
        except MalformedTrajectory as error:
            trajectory, rejection = None, InputRejected("malformed", f"reference payload is not a JointTrajectory: "
                                                                     f"{error}")
        except InputRejected as error:
            trajectory, rejection = None, error
        except _Closed:
            raise
        except Exception:  # a bug: refuse this reference loudly, keep serving the next ones
            trajectory, rejection = None, InputRejected("decoder_error", "reference decoder failed:\n"
                                                                         + traceback.format_exc())
        return LoadedReference(trajectory, rejection, stamp_ns, point_count, len(payload),
                               time.perf_counter() - started, bounds)
