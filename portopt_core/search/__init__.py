"""Grid search over the permitted region, with resilience (Algorithm 1), in parallel.

Every distinct location (grid ports, then their neighbours) is simulated once:
a neighbour that coincides with a grid port (±5 cm / ±5° on the default grid) or
with another port's neighbour reuses that run. Runs go to worker processes (one
:class:`~portopt_core.sim.simulate.Simulator` each, created once per worker); results
stream back in completion order through ``on_result`` for live displays.

The package's modules, one concern each:

* :mod:`.summary`: one simulation's JSON-ready summary, the location key;
* :mod:`.faults`: the ``PORTOPT_FAULT`` test hook, one port run so that a failure marks
  only that port;
* :mod:`.processes`: process plumbing shared with the app (spawn context, executors);
* :mod:`.pool`: the local worker pool and its watchdog;
* :mod:`.ranking`: a port's resilience block, the rankings, Table I;
* :mod:`.backends`: running batches locally (surviving dying workers) or on Dask;
* :mod:`.run`: :func:`run_search` itself and its result.

Everything public is importable from ``portopt_core.search`` as before.
"""

from __future__ import annotations

from .backends import MAX_DEATHS, MAX_UNEXPLAINED_BREAKS
from .faults import (
    FAULT_ENV,
    FAULT_EXIT_CODE,
    FAULT_KINDS,
    QPFAIL_STEP,
    fault_summary,
    parse_faults,
)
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
    "FAULT_ENV",
    "FAULT_EXIT_CODE",
    "FAULT_KINDS",
    "MAX_DEATHS",
    "MAX_UNEXPLAINED_BREAKS",
    "OWN_POOL_GRACE_S",
    "PORT_TIMEOUT_S",
    "QPFAIL_STEP",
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
    "parse_faults",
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
