"""The server log: a connection that never spoke HTTP is not an error.

A health check, a port probe or a load balancer opens a TCP connection to the page's
port and closes it (or sends something that is not HTTP). websockets, under viser,
then logs ``opening handshake failed`` with three chained tracebacks (EOFError,
InvalidMessage, ...), about 30 lines for nothing. viser hides *every* ``opening
handshake failed`` record, but only from the first HTTP request on, so a probe before
the first page load is loud, and afterwards a request the server itself fails on (an
exception while answering it) is silent.

:func:`install` puts one filter on websockets' server logger that decides for both:

- the peer did not speak HTTP / WebSocket (no request, not HTTP, a bad upgrade, the
  connection dropped): one quiet line the first time, nothing afterwards;
- the server failed while handling a request: logged with its traceback, as an error
  of ``portopt.app`` (so viser's blanket filter cannot hide it).

``PORTOPT_DEBUG=1`` logs every failed handshake with its traceback.
"""

from __future__ import annotations

import logging
import os
import threading

from websockets.exceptions import InvalidHandshake

#: websockets' logger of server connections (viser's handshakes are logged there).
WS_LOGGER = "websockets.server"
HANDSHAKE_FAILED = "opening handshake failed"
#: Where the server's own request failures go (with their traceback).
log = logging.getLogger("portopt.app")

#: The peer's fault: it sent no (valid) HTTP request or went away during the handshake.
PEER_ERRORS: tuple[type[BaseException], ...] = (InvalidHandshake, EOFError, ConnectionError)


def is_peer_error(exc: BaseException | None) -> bool:
    """True when a failed handshake was caused by the peer, not by the server.

    websockets raises what the peer caused as :class:`InvalidHandshake` (no request,
    not HTTP, a bad upgrade; the cause chained) or as the lost connection itself; an
    exception of the server's own request handling is raised as it is.
    """
    return isinstance(exc, PEER_ERRORS)


def _peer(record: logging.LogRecord) -> str:
    conn = getattr(record, "websocket", None)
    addr = getattr(conn, "remote_address", None)
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"[{addr[0]}]:{addr[1]}" if ":" in str(addr[0]) else f"{addr[0]}:{addr[1]}"
    return "a client"


class HandshakeLog(logging.Filter):
    """Takes over websockets' ``opening handshake failed`` records (see the module)."""

    def __init__(self) -> None:
        super().__init__("")
        self._lock = threading.Lock()
        self.peer_errors = 0  # connections that did not speak HTTP (counted, not shown)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() != HANDSHAKE_FAILED:
            return True
        exc = record.exc_info[1] if record.exc_info else None
        debug = bool(os.environ.get("PORTOPT_DEBUG"))
        if not is_peer_error(exc):
            log.error(
                "portopt app: the server failed on a request from %s",
                _peer(record),
                exc_info=record.exc_info,
            )
            return False
        with self._lock:
            self.peer_errors += 1
            first = self.peer_errors == 1
        if debug:
            log.warning(
                "portopt app: %s sent no valid HTTP request",
                _peer(record),
                exc_info=record.exc_info,
            )
        elif first:
            log.warning(
                "portopt app: ignored a connection from %s that sent no valid HTTP request "
                "(%s; a port probe or health check?); later ones are not reported",
                _peer(record),
                exc,
            )
        return False


def install() -> HandshakeLog:
    """Put the filter on websockets' server logger (once per process); returns it."""
    logger = logging.getLogger(WS_LOGGER)
    for f in logger.filters:
        if isinstance(f, HandshakeLog):
            return f
    f = HandshakeLog()
    # First in the list: it must see the records before viser's filter drops them.
    logger.filters.insert(0, f)
    return f
