"""Which ports of a search the robot's clearance made infeasible (search JSON in, bool out).

Pure helpers on a port's ``portopt.search/1`` entry (a JSON mapping: this package lies
below ``search``, whose :mod:`~portopt_core.search.document` types it), shared by the
page's colours, the maps and the case report. The engine (``.check``) writes per
port a ``clearance`` block (``min_m``, ``link``, ``links``: each link's ``min_m`` and
``margin_m`` [m]).
"""

from __future__ import annotations

import math
from typing import Any

from ..case.values import CLEARANCE_DEFAULT_M


def port_link_margins(port: dict[str, Any] | None) -> dict[str, float]:
    """Margin [m] of each robot part of a port's clearance block, by its label
    ("arm link 6" → 0.02, "tool shaft" → 0.0); {} without a block."""
    block = (port or {}).get("clearance") or {}
    out: dict[str, float] = {}
    for lc in block.get("links") or []:
        label, m = lc.get("label"), lc.get("margin_m")
        if label is not None and m is not None:
            out[str(label)] = float(m)
    return out


def binding_margin(port: dict[str, Any] | None, default: float = CLEARANCE_DEFAULT_M) -> float:
    """The margin [m] of the port's binding link (the ``clearance.links`` entry whose label
    is ``clearance.link``), else ``default`` (the scene's default margin)."""
    block = (port or {}).get("clearance") or {}
    return port_link_margins(port).get(str(block.get("link")), default)


def collision_infeasible(
    port: dict[str, Any] | None, default_margin: float = CLEARANCE_DEFAULT_M
) -> bool:
    """Whether the robot's clearance makes this port infeasible ("infeasible by collision").

    The rule, on the engine's numbers rather than on its wording: the port is not
    feasible, it has a ``clearance`` block, and the block's binding link comes closer than
    its own margin (``clearance.min_m < margin``, the margin taken from the
    ``clearance.links`` entry whose label is ``clearance.link``; ``default_margin`` when
    that entry is missing). This is exactly the engine's ``Clearance.violated``, the test
    that turns a port infeasible with the clearance reason. A port that failed another
    check (RCM, QP) *and* has its robot inside the table or the body counts too: the robot
    does collide there, and the panel shows both the reason and the clearance. A port with
    no block (not tracked: unreachable, off the skin, a fault; or an engine without the
    check) never does.
    """
    if not port or port.get("feasible"):
        return False
    block = port.get("clearance")
    if not isinstance(block, dict):
        return False
    d = block.get("min_m")
    if d is None:
        return False
    try:
        d = float(d)
    except (TypeError, ValueError):
        return False
    if not math.isfinite(d):
        return False
    return d < binding_margin(port, default_margin)


def organ_infeasible(port: dict[str, Any] | None) -> bool:
    """Whether the tool crossing an organ makes this port infeasible: the port is not
    feasible and its ``organs`` block (:mod:`portopt_core.sim.organ_check`) has an organ that is not
    displaceable with ``clearance_m < -tolerance_m``, the engine's own test. A port the
    robot's clearance already made infeasible counts as a collision first (its reason)."""
    if not port or port.get("feasible") or collision_infeasible(port):
        return False
    block = port.get("organs")
    if not isinstance(block, dict):
        return False
    tol = block.get("tolerance_m")
    if not isinstance(tol, (int, float)):
        return False
    for o in block.get("organs") or []:
        d = o.get("clearance_m")
        if not o.get("displaceable") and isinstance(d, (int, float)) and d < -tol:
            return True
    return False
