"""What the page knows about a search: results as they arrive, then the finished result.

Pure bookkeeping (no viser, no threads of its own), guarded by one lock because the
search thread writes while the UI loop and callbacks read. While a search runs, a
grid port's entry is assembled as soon as it and (with resilience) its 12 neighbours
have arrived, with the engine's own :func:`portopt_core.search.assemble_port`, so
F* appears live; when the search ends its ``portopt.search/1`` document replaces the
live entries and is what ``Export port`` uses.
"""

from __future__ import annotations

import threading
from typing import Any

from portopt_core.case.scene import Scene
from portopt_core.search import (
    Key,
    SearchResult,
    assemble_port,
    key,
    rank_key_plain,
    rank_key_resilient,
)
from portopt_core.search.bases import offset_of
from portopt_core.search.document import SearchDocument
from portopt_core.search.resilience import neighbours

#: The engine's ranking rules (one definition, shared with the search).
rank_plain = rank_key_plain
rank_resilient = rank_key_resilient


def search_size(scene, resilience: bool) -> tuple[int, int]:
    """(candidate ports, distinct simulations) a search of ``scene``'s region runs
    (``scene`` may also be the Region itself).

    With resilience each port's 12 neighbours are simulated too; a location shared by
    several ports (or a neighbour that is a grid port) is simulated once.
    """
    region = getattr(scene, "region", scene)
    grid = [key(z, a) for z, a in region.ports()]
    seen = set(grid)
    if resilience:
        for g in grid:
            seen.update(key(z, a) for z, a in neighbours(*g))
    return len(grid), len(seen)


#: A robot base's offset from the scene's (dx [m], dy [m], dyaw [deg]); None: a search
#: of the scene's base alone.
BaseKey = tuple[float, float, float] | None


#: The offset of the base a summary or port entry was simulated from (None: none).
base_of = offset_of


class SearchState:
    """Results of the current (or last) search, keyed by (z [m], α [deg]).

    A search over robot bases keeps each base's results apart; ``summaries`` and
    ``ports`` are those of the base in view (``base``: set_base), so every reader of
    one base's map is unchanged. ``best_pair`` is over all bases.
    """

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.run_id = 0
        self.scene: Scene | None = None
        self.resilience = True
        self.running = False
        self.cancelled = False
        self.error = ""
        self.done = 0
        self.total = 0
        #: Distinct locations of the whole problem (grid + neighbours); ``unique - total``
        #: were skipped: no answer depends on them (portopt_core.search.needed).
        self.unique = 0
        self.grid: list[Key] = []
        self.summaries: dict[Key, dict[str, Any]] = {}
        self.ports: dict[Key, dict[str, Any]] = {}
        #: The candidate bases (offsets; [None] without a base grid), the one in view, and
        #: each one's (summaries, ports).
        self.bases: list[BaseKey] = [None]
        self.base: BaseKey = None
        self._views: dict[BaseKey, tuple[dict, dict]] = {None: (self.summaries, self.ports)}
        #: Whether the page chose the base in view (else the search's best pair shows).
        self.base_chosen = False
        self.result: SearchResult | None = None
        #: The finished search's ``portopt.search/1`` document, as JSON and typed.
        self.document: dict[str, Any] | None = None
        self.search: SearchDocument | None = None
        self.version = 0  # bumped on every change (the UI loop redraws when it moves)

    # ------------------------------------------------------------ writing
    def start(self, scene: Scene, resilience: bool) -> int:
        """Forget everything and get ready for a new search; returns its run id."""
        with self.lock:
            self.run_id += 1
            self.scene = scene
            self.resilience = resilience
            self.running = True
            self.cancelled = False
            self.error = ""
            self.done = 0
            self.grid = [key(z, a) for z, a in scene.region.ports()]
            grid = scene.robot.base_grid
            self.bases = list(grid.offsets()) if grid is not None else [None]
            self.total = self.unique = search_size(scene, resilience)[1] * len(self.bases)
            self._views = {b: ({}, {}) for b in self.bases}
            self.base_chosen = False
            self._view(self.bases[0])
            self.result = None
            self.document = None
            self.search = None
            self.version += 1
            return self.run_id

    def add(self, run_id: int, summary: dict[str, Any], done: int, total: int) -> bool:
        """Record one simulation of run ``run_id``; False (ignored) if that run is stale."""
        with self.lock:
            if run_id != self.run_id or not self.running:
                return False
            k = key(summary["z_m"], summary["alpha_deg"])
            view = self._views.get(base_of(summary))
            if view is None:
                return False
            summaries, ports = view
            summaries[k] = {kk: vv for kk, vv in summary.items() if kk != "grid"}
            self.done, self.total = done, total
            touched = [k] if k in self._grid_set() else []
            if self.resilience:
                touched += [g for g in self._owners(k)]
            for g in dict.fromkeys(touched):
                self._assemble(g, summaries, ports)
            self.version += 1
            return True

    def finish(self, run_id: int, result: SearchResult | None, error: str = "") -> bool:
        """The search ended (``result`` None when it failed with ``error``)."""
        with self.lock:
            if run_id != self.run_id:
                return False
            # ``document`` and ``running`` are what waiters poll (without the lock): they
            # change last, once everything they announce is in place.
            self.error = error
            if result is not None:
                document = result.to_dict()
                self.result = result
                self.search = SearchDocument.from_dict(document)
                self.cancelled = result.cancelled
                final: dict[BaseKey, dict[Key, dict[str, Any]]] = {b: {} for b in self.bases}
                for p in document["ports"]:
                    final.setdefault(base_of(p), {})[key(p["z_m"], p["alpha_deg"])] = p
                self._views = {b: (self._views.get(b, ({}, {}))[0], final[b]) for b in final}
                best = document.get("best") or document.get("best_plain")
                # The best pair's base comes into view unless the page chose one.
                shown = base_of(best) if best and not self.base_chosen else self.base
                self._view(shown if shown in self._views else self.bases[0])
                # The counters follow the search's own result: simulations that finished
                # after Cancel are in it (and in its ports) although their live results
                # were dropped, so the live count would read fewer simulations than the
                # ports they scored.
                st = result.stats
                # (+ the locations proven out of reach from a base: delivered, not simulated)
                self.done = int(st["simulations"]) + int(st["reused"]) + int(st.get("proved", 0))
                # Locations the search skipped (no answer depended on them) are not work
                # left: a finished search's bar is full.
                self.total = int(st["unique_locations"]) - int(st.get("skipped", 0))
                self.document = document
            self.running = False
            self.version += 1
            return True

    def clear(self) -> None:
        """Forget every result (the case changed)."""
        with self.lock:
            self.run_id += 1
            self.running = False
            self.scene = None
            self.bases = [None]
            self._views = {None: ({}, {})}
            self.base_chosen = False
            self._view(None)
            self.result = None
            self.document = None
            self.search = None
            self.done = self.total = self.unique = 0
            self.grid = []
            self.error = ""
            self.cancelled = False
            self.version += 1

    # ------------------------------------------------------------ reading
    def port(self, k: Key) -> dict[str, Any] | None:
        """The port entry at k (live or final; the refined optimum, a lattice port in no
        list but ``best_refined``, too), or None."""
        with self.lock:
            p = self.ports.get(k)
            if p is None:
                r = self.refined()
                if r is not None and key(r["z_m"], r["alpha_deg"]) == k:
                    return r
            return p

    def refined(self) -> dict[str, Any] | None:
        """The finished search's refined optimum (``best_refined``, with Refine), or None."""
        with self.lock:
            if self.search is None or self.search.best_refined is None:
                return None
            return self.document["best_refined"]

    def set_base(self, base: BaseKey) -> bool:
        """Bring base ``base``'s results into view (the page chose it); False if the
        search has no such base."""
        with self.lock:
            if base not in self._views:
                return False
            self.base_chosen = True
            self._view(base)
            self.version += 1
            return True

    def base_best(self) -> dict[BaseKey, dict[str, Any] | None]:
        """Each base's resilient optimum (plain without resilience), live or final."""
        with self.lock:
            views = self._views.items()
            return {b: self._optima(list(ports.values()))[0] for b, (_s, ports) in views}

    def best_pair(self) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """(resilient optimum, plain optimum) over every base: entries with their
        ``base`` block in a search over bases (the search's own once it has ended)."""
        with self.lock:
            if len(self._views) == 1:
                return self.best()
            if self.document is not None:
                return self.document.get("best"), self.document.get("best_plain")
            return self._optima([p for _s, ps in self._views.values() for p in ps.values()])

    def best(self) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """(resilient optimum, plain optimum) — the search's own once it has ended; in a
        search over bases, those of the base in view."""
        with self.lock:
            if self.search is not None and len(self._views) == 1:
                b, bp = self.search.best, self.search.best_plain
                return (
                    self.ports.get(b.key) if b else None,
                    self.ports.get(bp.key) if bp else None,
                )
            return self._optima(list(self.ports.values()))

    def _optima(self, ports: list[dict[str, Any]]) -> tuple[dict | None, dict | None]:
        """(resilient, plain) optimum of ``ports`` by the engine's ranking rules."""
        plain = [p for p in ports if rank_plain(p)[0] == 0]
        best_plain = min(plain, key=rank_plain) if plain else None
        if not self.resilience:
            return best_plain, best_plain
        res = [p for p in ports if rank_resilient(p)[0] == 0]
        return (min(res, key=rank_resilient) if res else None), best_plain

    def rank_of(self, k: Key) -> tuple[int | None, int]:
        """(rank of port k, number of ranked ports) in the current ranking."""
        with self.lock:
            p = self.ports.get(k)
            if p is None:
                return None, len(self.ports)
            if "rank_at_base" in p:  # a search over bases: the rank at the base in view
                return p["rank_at_base"], len(self.ports)
            if "rank" in p:
                return p["rank"], len(self.ports)
            rk = rank_resilient if self.resilience else rank_plain
            order = sorted(self.ports, key=lambda q: rk(self.ports[q]))
            return order.index(k) + 1, len(order)

    def scored(self) -> int:
        """Grid ports with their ranking score: with resilience, the port and all its 12
        neighbours simulated (F* known, or known not to exist); without, the port itself."""
        with self.lock:
            if not self.resilience:
                return len(self.ports)
            return sum(1 for p in self.ports.values() if p.get("resilience") is not None)

    def completeness(self) -> dict[str, Any]:
        """``{"complete", "ports_scored", "ports_total"}`` of the current search (as
        :func:`portopt_core.outputs.export.search_summary` says it of a search document)."""
        with self.lock:
            n, total = self.scored(), len(self.grid)
            return {
                "complete": self.document is not None and not self.cancelled and n == total,
                "ports_scored": n,
                "ports_total": total,
            }

    def snapshot(self) -> dict[str, Any]:
        """A consistent copy of the counters for the UI."""
        with self.lock:
            return {
                "scored": self.scored(),
                "run_id": self.run_id,
                "running": self.running,
                "done": self.done,
                "total": self.total,
                "skipped": max(0, self.unique - self.total),
                "cancelled": self.cancelled,
                "error": self.error,
                "finished": self.document is not None,
                # Simulations that raised (stats.faults): never a quiet "infeasible".
                "faults": int(self.search.stats.faults or 0) if self.search else 0,
                "version": self.version,
                "ports": len(self.ports),
                "grid": len(self.grid),
            }

    # ------------------------------------------------------------ internals
    def _grid_set(self) -> set[Key]:
        if getattr(self, "_gs_for", None) is not self.grid:
            self._gs = set(self.grid)
            self._gs_for = self.grid
            self._owner_map: dict[Key, list[Key]] = {}
            if self.resilience:
                for g in self.grid:
                    for n in neighbours(*g):
                        self._owner_map.setdefault(key(*n), []).append(g)
        return self._gs

    def _owners(self, k: Key) -> list[Key]:
        self._grid_set()
        return self._owner_map.get(k, [])

    def _view(self, base: BaseKey) -> None:
        self.base = base
        self.summaries, self.ports = self._views[base]

    def _assemble(self, g: Key, summaries: dict, ports: dict) -> None:
        center = summaries.get(g)
        if center is None:
            return
        if not self.resilience:
            ports[g] = dict(center, resilience=None)
            return
        # Neighbours not (yet) simulated are None: the engine's own rule then says whether
        # F* is already decided (an infeasible centre or neighbour) or still open.
        ns = [key(z, a) for z, a in neighbours(*g)]
        ports[g] = assemble_port(center, [summaries.get(n) for n in ns])
