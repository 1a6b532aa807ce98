"""The search over (robot base, port) pairs: ``robot.base_grid``'s candidate bases.

Each base is searched as its own case (the scene with the robot placed there, no grid),
so everything a search does holds per base: the reach from that base, the task, the
clearance and the organs, resilience over the port's neighbours at that base, the result
store (one case per base), the back-end. Ports proven out of reach from a base
(:class:`~portopt_core.sim.reach.ReachBound`) are not simulated: they are infeasible
whatever the simulation would say, and their neighbours then need no simulation either
(module .needed), so every feasibility, F, F*, rank and optimum equals the ``exhaustive``
search's; only such a port's reason differs (the proof, not the IK's miss).

The document: every port block names its ``base`` (``xyz_m`` [m] and ``rpy_deg`` [deg] in
the world frame, and its ``offset`` from the scene's base); ``rank`` is over all pairs
(``rank_at_base`` within its base); ``best``/``best_plain`` are pairs with their base;
``table`` (Table I) is the best pair's base's; ``bases`` lists each base's optimum and
counts (the per-base map is its ports); ``stats`` sums the bases'. docs/method.md,
"The robot's base".
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

from .. import testing
from ..case.scene import Scene
from ..robot.model import Robot
from ..sim.reach import ReachBound
from ..sim.simulate import ControllerConfig, PortRun
from ..sim.task_plan import PortGeometry, port_geometry
from .pool import WorkerPool, default_workers
from .ranking import best_by, no_resilient_reason, rank_key_plain, rank_key_resilient
from .result import OWN_POOL_GRACE_S, SearchResult
from .summary import Key, summarise

__all__ = ["PROOF_PREFIX", "BaseOffset", "base_block", "base_scene", "offset_of", "search_bases"]

BaseOffset = tuple[float, float, float]

#: How the reason of a location proven out of reach begins (the simulation's own reach
#: failures begin "reach: the arm cannot bring the tool to the port").
PROOF_PREFIX = "reach: out of reach from this base"

#: stats keys summed over the bases (the others are the same for every base, or below).
_SUMMED = (
    "simulations", "requested_simulations", "unique_locations",
    "shared_with_grid_or_other_neighbours", "skipped", "rounds", "steps", "reused",
    "faults", "worker_deaths", "pool_restarts", "timeouts", "grid_ports", "feasible_ports",
    "proved", "refine_simulations",
)  # fmt: skip


def base_scene(scene: Scene, offset: BaseOffset) -> Scene:
    """``scene`` with its robot at ``offset`` (dx [m], dy [m], dyaw [deg]) from its base and
    no base grid: the case one base's search runs."""
    return dataclasses.replace(scene, robot=scene.robot.at_offset(*offset))


def base_block(scene: Scene, offset: BaseOffset) -> dict[str, Any]:
    """A port's ``base`` block: the base pose in the world frame and its offset."""
    placed = scene.robot.at_offset(*offset)
    return {
        "xyz_m": [float(v) for v in placed.base_xyz_m],
        "rpy_deg": [float(v) for v in placed.base_rpy_deg],
        "offset": {"dx_m": offset[0], "dy_m": offset[1], "dyaw_deg": offset[2]},
    }


class _Prover:
    """Which locations are out of reach from one base, proven without a simulation."""

    def __init__(
        self, scene: Scene, config: ControllerConfig, geometry: dict[Key, PortGeometry]
    ) -> None:
        self._scene = scene
        self._bound = ReachBound.of(
            Robot(base_transform=scene.robot.base_transform()),
            config.reach_tol_m,
            config.reach_axis_tol_deg,
        )
        self._geometry = geometry  # shared by the bases: a port's place needs no robot

    def __call__(self, k: Key) -> dict[str, Any] | None:
        g = self._geometry.get(k)
        if g is None:
            g = self._geometry[k] = port_geometry(self._scene, *k)
        if g.off_skin:
            return None  # the simulation says why, at once
        gap = self._bound.gap_m(g.position_m, g.direction)
        if not gap > 0:
            return None
        reason = (
            f"{PROOF_PREFIX} (the arm's wrist would have to be {gap * 1e3:.0f} mm beyond its "
            "fully stretched length to bring the tool to the port)"
        )
        nan = float("nan")
        return dict(summarise(PortRun(g, False, reason, None, nan, nan, nan, nan, 0)), proved=True)


def search_bases(
    scene: Scene,
    *,
    run: Callable[..., Any],
    on_result: Callable[[dict[str, Any], int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: bool = False,
    workers: int | None = None,
    pool: WorkerPool | None = None,
    dask_address: str | None = None,
    config: ControllerConfig | None = None,
    **kwargs: Any,
) -> Any:
    """Search every base of ``scene.robot.base_grid`` with ``run`` (:func:`.run_search`),
    one base after the other on one pool, and merge (see the module). ``on_result``
    gets each summary with its ``base`` block; ``done``/``total`` over all bases."""
    t0 = time.perf_counter()
    config = config or ControllerConfig()
    offsets = scene.robot.base_grid.offsets()
    own = None
    if pool is None and dask_address is None:
        pool = testing.shared_pool()
        if pool is None:
            own = pool = WorkerPool(workers or default_workers(), warm=None)
    per_base = scene.region.size * (13 if kwargs.get("resilience", True) else 1)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=per_base * len(offsets), unit="sim", desc="simulations",
                   leave=True, dynamic_ncols=True)  # fmt: skip
    geometry: dict[Key, PortGeometry] = {}
    results: list[tuple[BaseOffset, Any]] = []
    done_before = 0
    last = [0]  # the current base's latest ``done``
    try:
        for i, off in enumerate(offsets):
            sub = base_scene(scene, off)
            block = base_block(scene, off)
            left = len(offsets) - i - 1

            def relay(
                summary: dict[str, Any], done: int, total: int,
                block=block, before=done_before, left=left,
            ) -> None:  # fmt: skip
                last[0] = done
                d, t = before + done, before + total + left * per_base
                if bar is not None:
                    bar.total = t
                    bar.desc = f"simulations (base {len(results) + 1}/{len(offsets)})"
                    bar.n = d
                    bar.refresh()
                if on_result is not None:
                    on_result(dict(summary, base=block), d, t)

            res = run(
                sub,
                config=config,
                pool=pool,
                dask_address=dask_address,
                workers=workers,
                on_result=relay,
                should_stop=should_stop,
                prove=_Prover(sub, config, geometry),
                **kwargs,
            )
            results.append((off, res))
            done_before += last[0]
            last[0] = 0
            if res.cancelled:
                break
    finally:
        if own is not None:
            own.shutdown(grace_s=OWN_POOL_GRACE_S)
        if bar is not None:
            bar.close()
    return _merge(scene, config, results, kwargs.get("resilience", True), t0, SearchResult)


def _merge(
    scene: Scene,
    config: ControllerConfig,
    results: list[tuple[BaseOffset, Any]],
    resilience: bool,
    t0: float,
    result_type: type,
) -> Any:
    """One search result over the bases' (see the module)."""
    ports: list[dict[str, Any]] = []
    bases: list[dict[str, Any]] = []
    for off, res in results:
        block = base_block(scene, off)
        for p in res.ports:
            ports.append(dict(p, base=block, rank_at_base=p.get("rank")))
        bases.append(_base_summary(block, res))
    rank_key = rank_key_resilient if resilience else rank_key_plain
    order = sorted(range(len(ports)), key=lambda i: rank_key(ports[i]))
    for r, i in enumerate(order, start=1):
        ports[i]["rank"] = r
    best_plain = _best(results, "best_plain", rank_key_plain, scene)
    best = _best(results, "best", rank_key_resilient, scene) if resilience else best_plain
    lead = best or best_plain
    table_of = next((res for off, res in results if lead and off == offset_of(lead)), None)
    stats = _stats(results, ports, resilience, best, t0)
    extra: dict[str, Any] = {}
    if any("best_refined" in res.extra for _o, res in results):
        refined = [
            (off, res) for off, res in results if res.extra.get("best_refined") is not None
        ]
        pick = _best(refined, "best_refined", rank_key_resilient, scene, extra=True)
        extra["best_refined"] = pick
        extra["refined"] = None
        if pick is not None:
            src = next(res for off, res in refined if off == offset_of(pick))
            extra["refined"] = dict(src.extra["refined"], base=pick["base"])
    extra["bases"] = bases
    return result_type(
        scene,
        config,
        ports,
        best,
        best_plain,
        table_of.table if table_of is not None else (results[0][1].table if results else []),
        stats,
        resilience,
        any(res.cancelled for _o, res in results),
        extra,
    )


def offset_of(entry: dict[str, Any]) -> BaseOffset | None:
    """The offset of the base a summary or port entry (JSON) was simulated from; None
    for one of a search of the scene's base alone (no ``base`` block)."""
    b = entry.get("base")
    if not b:
        return None
    o = b["offset"]
    return (o["dx_m"], o["dy_m"], o["dyaw_deg"])


def _best(
    results: list[tuple[BaseOffset, Any]],
    name: str,
    rank_key: Callable[[dict[str, Any]], tuple[int, float]],
    scene: Scene,
    extra: bool = False,
) -> dict[str, Any] | None:
    """The best of the bases' optima ``name`` by ``rank_key``, with its base block (the
    first base wins a tie, as the first port does within a base)."""
    cands = []
    for off, res in results:
        b = res.extra.get(name) if extra else getattr(res, name)
        if b is not None:
            cands.append(dict(b, base=base_block(scene, off)))
    return best_by(cands, rank_key)


def _base_summary(block: dict[str, Any], res: Any) -> dict[str, Any]:
    """One base's line of the document's ``bases`` list."""

    def brief(p: dict[str, Any] | None) -> dict[str, Any] | None:
        if p is None:
            return None
        return {
            "z_m": p["z_m"],
            "alpha_deg": p["alpha_deg"],
            "F": (p.get("metrics") or {}).get("F"),
            "F_star": (p.get("resilience") or {}).get("F_star"),
        }

    s = res.stats
    return {
        **block,
        "feasible_ports": s["feasible_ports"],
        "best": brief(res.best if res.resilience else None),
        "best_plain": brief(res.best_plain),
        "simulations": s["simulations"],
        "skipped": s["skipped"],
        "proved": s.get("proved", 0),
        "reused": s["reused"],
        "wall_s": s["wall_s"],
        "no_resilient_reason": s["no_resilient_reason"],
    }


def _stats(
    results: list[tuple[BaseOffset, Any]],
    ports: list[dict[str, Any]],
    resilience: bool,
    best: dict[str, Any] | None,
    t0: float,
) -> dict[str, Any]:
    """The bases' stats, summed where they count, with the whole search's wall time."""
    if not results:
        return {"bases": 0, "wall_s": time.perf_counter() - t0}
    first = results[0][1].stats
    stats = dict(first)
    for k in _SUMMED:
        if k in first:
            stats[k] = sum(res.stats.get(k, 0) for _o, res in results)
    firsts = [res.stats["first_result_s"] for _o, res in results]
    stats["first_result_s"] = next((f for f in firsts if f is not None), None)
    stats["workers"] = max(res.stats["workers"] for _o, res in results)
    stats["wall_s"] = time.perf_counter() - t0
    stats["no_resilient_reason"] = (
        no_resilient_reason(ports) if resilience and best is None else None
    )
    stats["bases"] = len(results)
    return stats
