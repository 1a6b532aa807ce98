"""Plotly figures for the page: the Fig. 6-style map over the (z, α) grid, and the
per-step cost / dexterity / field curves of the selected port with its phases.

The figure builders are :mod:`portopt_core.outputs.figures` (the case report draws the same
figures); what is here is the page's plotly guard.
"""

from __future__ import annotations

#: Run on every page once plotly.js is there (see :func:`guard_plotly`).
PLOTLY_GUARD_JS = r"""
(() => {
  const guard = (P) => {
    if (!P || P.__portoptGuard) return;
    const react = P.react;
    P.react = function (gd, ...rest) {
      const drawn = react.call(this, gd, ...rest);
      if (!drawn || typeof drawn.catch !== "function") return drawn;
      return drawn.catch((err) => {
        // The plot's div was purged while this draw was in flight: nothing is left
        // to draw into, and plotly's last step reads the purged layout. Any other
        // failure stays an uncaught rejection on the page.
        if (gd && typeof gd === "object" && gd._fullLayout === undefined) return gd;
        throw err;
      });
    };
    P.__portoptGuard = true;
  };
  if (window.Plotly !== undefined) {
    guard(window.Plotly);
    return;
  }
  // plotly.js is not there yet (viser sends it with the first plot): guard it on arrival.
  let plotly;
  Object.defineProperty(window, "Plotly", {
    configurable: true,
    enumerable: true,
    get: () => plotly,
    set: (value) => {
      plotly = value;
      guard(value);
    },
  });
})();
"""


def guard_plotly(server) -> None:
    """Make every page's plots survive being unmounted while they draw.

    viser's plot component purges a plot without awaiting its ``Plotly.react`` promise, whose
    rejection (``reading '_redrawFromAutoMarginCount'``) is then an uncaught page error, on
    every page load and whenever a plot unmounts mid-draw. The guard handles that rejection,
    and only that one. Call it before the first ``gui.add_plotly`` (which sends plotly.js): a
    page then wraps ``Plotly.react`` as soon as plotly.js defines it. The failure in full:
    docs/method.md, ``app/plots.py``.
    """
    from .page import run_on_every_page

    run_on_every_page(server, PLOTLY_GUARD_JS)
