"""A search's result (:class:`SearchResult`): what ``run_search`` returns and writes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .. import __version__
from ..case.scene import Scene
from ..sim.simulate import ControllerConfig
from .summary import SCHEMA

#: When a search that made its own pool ends, how long a batch still running may take
#: to finish [s] before its worker is terminated (its result is not used).
OWN_POOL_GRACE_S = 2.0


@dataclass
class SearchResult:
    """Everything a search reports (see :meth:`to_dict` for the JSON contract)."""

    scene: Scene
    config: ControllerConfig
    ports: list[dict[str, Any]]
    best: dict[str, Any] | None
    best_plain: dict[str, Any] | None
    table: list[dict[str, Any]]
    stats: dict[str, Any]
    resilience: bool
    cancelled: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "software": __version__,
            "scene": self.scene.to_dict(),
            "scene_hash": self.scene.hash(),
            "controller": self.config.to_dict(),
            "resilience_enabled": self.resilience,
            "cancelled": self.cancelled,
            "ports": self.ports,
            "best": self.best,
            "best_plain": self.best_plain,
            "table": self.table,
            "stats": self.stats,
            # Only what was asked for: `best_refined` and `refined` with refine=True (a
            # search without refine writes neither key).
            **self.extra,
        }
