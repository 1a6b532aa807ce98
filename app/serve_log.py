"""The server log: a connection that never spoke HTTP is not an error.

A health check or port probe that opens a TCP connection and closes it makes websockets
log ``opening handshake failed`` with three chained tracebacks; viser's own filter hides
every such record, but only from the first HTTP request on. :func:`install` puts one
filter on websockets' server logger: a peer that did not speak HTTP / WebSocket is one quiet
line the first time, nothing afterwards; a server failure while handling a request is
logged with its traceback as an error of ``portopt.app``. ``PORTOPT_DEBUG=1`` logs every
failed handshake with its traceback. Details: docs/method.md, ``app/serve_log.py``.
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
