"""portopt engine: robot model, scene, task plan, hierarchical QP controller, scores, search."""

from __future__ import annotations

__version__ = "0.1.0"
