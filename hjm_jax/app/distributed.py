"""Batch runs over several processes (one per host) with `jax.distributed`.

Each process takes a fixed share of the sequence list (every `count`-th, from its index),
tracks it on its own devices and writes its own tracks; the processes then exchange their
per-sequence results through the coordination service's key-value store and process 0
writes the one summary. The coordination is JAX's own (`jax.distributed.initialize`): no
scheduler of our own, nothing shared between hosts but the coordinator's address. A process
that stops is named by the others, which exit 2 instead of waiting for it; the tracks
written stay, and the same command with `--resume` finishes the run.
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any, NamedTuple

from hjm_jax.errors import InputError

# Each process says it is alive by bumping a counter in the coordination service's key-value
# store every BEAT_SECONDS; a process whose counter has not moved for DEAD_AFTER seconds while
# the others wait for its results has stopped (killed, out of memory, its host lost). JAX's own
# failure detection (its heartbeat timeout) is set well beyond ours: it aborts the survivors
# with a native crash report, where ours names the process in one line and exits 2.
# `HJM_PEER_TIMEOUT` (seconds) changes DEAD_AFTER, e.g. for hosts that pause for long.
BEAT_SECONDS = 2.0
DEAD_AFTER = 30.0
JAX_HEARTBEAT_TIMEOUT = 3600


class ProcessLost(Exception):
    """Processes of the run stopped before giving their results."""

    def __init__(self, ranks: list[int], why: str):
        super().__init__(why)
        self.ranks = ranks


class ProcessGroup(NamedTuple):
    """Where this process sits among the processes of one batch run.

    `coordinator` None with `count` None means: let `jax.distributed.initialize` find the
    cluster from its environment (SLURM, Open MPI, ...); `count` 1 means a single process.
    """

    coordinator: str | None = None
    count: int | None = 1
    index: int | None = 0

    @property
    def single(self) -> bool:
        return self.count == 1

    def share(self, items: list) -> list:
        """This process's share of `items`: every `count`-th, from its index."""
        if self.single:
            return list(items)
        import jax

        return list(items[rank(self) :: jax.process_count()])


ONE_PROCESS = ProcessGroup()


def process_group(
    coordinator: str | None, count: int | None, index: int | None, auto: bool = False
) -> ProcessGroup:
    """Validate the `hjm batch` process options (no JAX involved)."""
    given = [v is not None for v in (coordinator, count, index)]
    if auto:
        if any(given):
            raise InputError(
                "--distributed: finds the cluster itself; leave out "
                "--coordinator, --num-processes and --process-id"
            )
        return ProcessGroup(None, None, None)
    if not any(given):
        return ONE_PROCESS
    if not all(given):
        raise InputError(
            "--coordinator, --num-processes and --process-id go together "
            "(or --distributed to find them from the cluster)"
        )
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--coordinator {coordinator}: expected HOST:PORT")
    if not 0 <= index < count:
        raise InputError(f"--process-id {index}: must be below --num-processes {count}")
    return ProcessGroup(coordinator, count, index)


def start(group: ProcessGroup) -> None:
    """Join the other processes (a no-op for a single process)."""
    if group.single:
        return
    import jax

    try:
        if group.coordinator is None:
            jax.distributed.initialize(heartbeat_timeout_seconds=JAX_HEARTBEAT_TIMEOUT)
        else:
            jax.distributed.initialize(
                coordinator_address=group.coordinator,
                num_processes=group.count,
                process_id=group.index,
                heartbeat_timeout_seconds=JAX_HEARTBEAT_TIMEOUT,
            )
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if group.coordinator is None:
            raise InputError(f"--distributed: no cluster found to join ({first})") from e
        raise InputError(
            f"--coordinator {group.coordinator}: could not join the processes ({first})"
        ) from e
    _BEATS.append(_Beat(_client(), jax.process_index()))
    _BEATS[-1].start()


def _client():
    from jax._src.distributed import global_state  # the coordination service's client

    return global_state.client


class _Beat(threading.Thread):
    """Bumps this process's counter in the key-value store every BEAT_SECONDS, until
    `halt()` (before the client shuts down: a beat inside a client that is being shut down
    aborted the process at exit), the store is gone, or the process ends (a daemon)."""

    def __init__(self, client, rank: int):
        super().__init__(daemon=True, name="hjm-beat")
        self.client, self.key = client, f"hjm/beat/{rank}"
        self.halted = threading.Event()

    def run(self) -> None:
        count = 0
        while not self.halted.is_set():
            try:
                self.client.key_value_set(self.key, str(count), allow_overwrite=True)
            except Exception:  # noqa: BLE001 - the coordinator is gone; the waiter reports it
                return
            count += 1
            self.halted.wait(BEAT_SECONDS)

    def halt(self) -> None:
        self.halted.set()
        self.join()


_BEATS: list[_Beat] = []  # this process's running beat, if it joined a group


def rank(group: ProcessGroup) -> int:
    """This process's index among the group's (0 for a single process)."""
    if group.single:
        return 0
    import jax

    return jax.process_index()


def stop(group: ProcessGroup) -> None:
    """Leave the group: the beat first, then JAX's client."""
    if not group.single:
        import jax

        while _BEATS:
            _BEATS.pop().halt()
        jax.distributed.shutdown()


def gather(group: ProcessGroup, value: Any) -> list[Any]:
    """Every process's `value` (JSON-able), in process order; on every process.

    Through the coordination service's key-value store, not a collective: a process that
    has stopped is noticed (its beat no longer moves) and raises `ProcessLost` naming it,
    where a collective would wait for it forever.
    """
    if group.single:
        return [value]
    import jax

    dead_after = float(os.environ.get("HJM_PEER_TIMEOUT", DEAD_AFTER))
    return exchange(_client(), jax.process_index(), jax.process_count(), value, dead_after)


def exchange(client, rank: int, count: int, value: Any, dead_after: float = DEAD_AFTER):
    """`gather` over a key-value client (`key_value_set`, `key_value_try_get`)."""

    def get(key):
        try:
            return client.key_value_try_get(key)
        except Exception as e:  # noqa: BLE001 - NOT_FOUND, or the store is gone
            if "NOT_FOUND" in str(e) or "not found" in str(e).lower():
                return None
            raise

    try:
        client.key_value_set(f"hjm/result/{rank}", json.dumps(value))
        results: dict[int, Any] = {}
        seen = {p: (None, time.monotonic()) for p in range(count)}
        while len(results) < count:
            now = time.monotonic()
            for p in range(count):
                if p in results:
                    continue
                text = get(f"hjm/result/{p}")
                if text is not None:
                    results[p] = json.loads(text)
                    continue
                beat = get(f"hjm/beat/{p}")
                if beat != seen[p][0]:
                    seen[p] = (beat, now)
            gone = [p for p in range(count) if p not in results and now - seen[p][1] > dead_after]
            if gone:
                raise ProcessLost(gone, f"no sign of life for {dead_after:.0f} s")
            if len(results) < count:
                time.sleep(0.2)
    except ProcessLost:
        raise
    except Exception as e:  # noqa: BLE001 - the coordination service itself is unreachable
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ProcessLost([0], f"the coordinator is unreachable ({first})") from e
    return [results[p] for p in range(count)]
