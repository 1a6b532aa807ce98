"""Grid search over the permitted region, with resilience (Algorithm 1), in parallel.

Every distinct location (grid ports, then their neighbours) is simulated once, in worker
processes (one :class:`~portopt_core.sim.simulate.Simulator` per case each); results stream
back in completion order through ``on_result``. Modules: :mod:`.summary` (a run's summary,
the location key), :mod:`.faults` (one port run so that a failure marks only that port),
:mod:`.processes` (spawn context, executors), :mod:`.pool` (the worker pool, its watchdog),
:mod:`.ranking` (resilience blocks, rankings, Table I), :mod:`.backends` (local or Dask),
:mod:`.run` (:func:`run_search`). Everything public is importable from here; the test
harness's fault injection is :mod:`portopt_core.testing`'s.
"""

from __future__ import annotations

from .backends import MAX_DEATHS, MAX_UNEXPLAINED_BREAKS
from .faults import fault_summary
from .pool import (
    PORT_TIMEOUT_S,
    SIMULATORS_PER_WORKER,
    WARM_TRIES,
    WATCH_PERIOD_S,
    WorkerPool,
    default_workers,
)
from .processes import (
    exit_with_parent,
    init_child,
    process_executor,
    spawn_context,
    stop_executor,
)
from .ranking import TABLE_ROWS, assemble_port, rank_key_plain, rank_key_resilient, table_one
from .run import OWN_POOL_GRACE_S, SearchResult, as_array, run_search, simulate_many
from .summary import SCHEMA, Key, key, summarise

__all__ = [
    "MAX_DEATHS",
    "MAX_UNEXPLAINED_BREAKS",
    "OWN_POOL_GRACE_S",
    "PORT_TIMEOUT_S",
    "SCHEMA",
    "SIMULATORS_PER_WORKER",
    "TABLE_ROWS",
    "WARM_TRIES",
    "WATCH_PERIOD_S",
    "Key",
    "SearchResult",
    "WorkerPool",
    "as_array",
    "assemble_port",
    "default_workers",
    "exit_with_parent",
    "fault_summary",
    "init_child",
    "key",
    "process_executor",
    "rank_key_plain",
    "rank_key_resilient",
    "run_search",
    "simulate_many",
    "spawn_context",
    "stop_executor",
    "summarise",
    "table_one",
]
