"""What a port can be coloured by, how values become colours, and the colour bar's HTML.

Moved to :mod:`portopt_core.measures` (the case report colours its maps with it too); the
page's modules and tests keep importing these names from here.
"""

from portopt_core.measures import (  # noqa: F401
    _VIRIDIS,
    BY_KEY,
    BY_LABEL,
    COLLISION_RGB,
    INFEASIBLE_RGB,
    MEASURES,
    NO_VALUE_RGB,
    ORGAN_RGB,
    PENDING_RGB,
    ROBUST_MIN_COUNT,
    ROBUST_QUANTILES,
    UNREACHABLE_RGB,
    Measure,
    Scale,
    _hex,
    _positional,
    _tick_span,
    _ticks,
    colormap,
    colour_bar_html,
    fmt,
    fmt_plain,
    hex_rgb,
    make_scale,
    port_colours,
    raw_value,
)
