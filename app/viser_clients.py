"""One log line, not a traceback, for a 3D-view client whose message viser cannot decode (or
that hangs up before its WebSocket handshake: a port check, a scanner).

viser decodes each websocket message of a client in the connection's handler; a message that is
not viser's msgpack (a port scanner, a mistyped script, a client of another viser version that
got past the version check) raises there, and the websockets library logs "connection handler
failed" with the whole traceback, once per message, while the connection is closed. That is a
client's mistake, not a fault of the server: :func:`quiet_malformed_messages` rewrites those
records into one line naming the client's error. Other records, and failures that do not come
out of viser's message decoding, are left as they are.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from types import TracebackType

#: The logger the websockets library's asyncio server reports handler failures on.
WEBSOCKETS_LOGGER = "websockets.server"
#: What it logs (with the traceback) when a connection ends or fails before its handshake.
HANDSHAKE_FAILED = "opening handshake failed"


def _decoding_in_viser(tb: TracebackType | None) -> bool:
    """Whether the traceback passes through viser's receiving side (its message consumer)."""
    import viser

    root = str(Path(viser.__file__).parent)
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_filename.startswith(root) and code.co_name in ("_message_consumer", "deserialize"):
            return True
        tb = tb.tb_next
    return False


class MalformedMessageFilter(logging.Filter):
    """Turns a "connection handler failed" record from viser's decoding into one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.exc_info or record.exc_info[1] is None:
            return True
        if _decoding_in_viser(record.exc_info[2]):
            record.msg = "3D view: closed a client connection that sent a malformed message (%s)"
        elif record.getMessage() == HANDSHAKE_FAILED:
            # a port check or scanner that connects and hangs up, or a client that is not a browser
            record.msg = "3D view: a connection ended without a WebSocket handshake (%s)"
        else:
            return True
        exc = record.exc_info[1]
        while exc.__cause__ is not None:  # the handshake's own reason, not the wrapper around it
            exc = exc.__cause__
        why = " ".join(str(exc).split())[:160]
        record.args = (f"{type(exc).__name__}: {why}" if why else type(exc).__name__,)
        record.exc_info, record.exc_text = None, None
        return True


def quiet_malformed_messages() -> None:
    """Install :class:`MalformedMessageFilter` on the websockets server logger (once per process),
    and silence viser's warning about each field of a client message that does not match its type
    (two lines per field and message; the message then fails as a whole, in one line)."""
    warnings.filterwarnings("ignore", message=r"\[viser\] .* does not match annotation", category=UserWarning)
    logger = logging.getLogger(WEBSOCKETS_LOGGER)
    if not any(isinstance(f, MalformedMessageFilter) for f in logger.filters):
        logger.addFilter(MalformedMessageFilter())
