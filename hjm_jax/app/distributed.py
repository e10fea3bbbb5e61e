"""Batch runs over several processes (one per host) with `jax.distributed`.

Each process takes a fixed share of the sequence list (every `count`-th, from its index),
tracks it on its own devices and writes its own tracks; the processes then exchange their
per-sequence results through JAX's collectives and process 0 writes the one summary. The
coordination is JAX's own (`jax.distributed.initialize`): no scheduler of our own, nothing
shared between hosts but the coordinator's address.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from typing import Any, NamedTuple

import numpy as np

from hjm_jax.errors import InputError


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
            jax.distributed.initialize()
        else:
            jax.distributed.initialize(
                coordinator_address=group.coordinator,
                num_processes=group.count,
                process_id=group.index,
            )
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if group.coordinator is None:
            raise InputError(f"--distributed: no cluster found to join ({first})") from e
        raise InputError(
            f"--coordinator {group.coordinator}: could not join the processes ({first})"
        ) from e


def rank(group: ProcessGroup) -> int:
    """This process's index among the group's (0 for a single process)."""
    if group.single:
        return 0
    import jax

    return jax.process_index()


def stop(group: ProcessGroup) -> None:
    if not group.single:
        import jax

        jax.distributed.shutdown()


def gather(group: ProcessGroup, value: Any) -> list[Any]:
    """Every process's `value` (JSON-able), in process order; on every process."""
    if group.single:
        return [value]
    from jax.experimental import multihost_utils

    with _native_stdout_silenced():
        return _gather(multihost_utils, value)


def _gather(multihost_utils, value):
    data = np.frombuffer(json.dumps(value).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([data.size], np.int32)))
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[: data.size] = data
    every = np.asarray(multihost_utils.process_allgather(padded))
    return [json.loads(bytes(every[p, : int(n)])) for p, n in enumerate(sizes.reshape(-1))]


@contextlib.contextmanager
def _native_stdout_silenced():
    """Keep native libraries' chatter off stdout (Gloo announces its peers when the first
    collective connects); Python's own prints are flushed first and unaffected after."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
