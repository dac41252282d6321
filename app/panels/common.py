"""Shared helpers for the panels: error notifications and a callback guard."""

from __future__ import annotations

import functools
import logging
import traceback
from collections.abc import Callable
from typing import Any

import viser

from core.errors import ImuPanoramaError

log = logging.getLogger("imu_panorama.app")


def notify(server: viser.ViserServer, client: viser.ClientHandle | None, title: str,
           body: str, *, error: bool = False, seconds: float | None = 8.0) -> None:
    """Show a notification to ``client`` (or every connected tab when None)."""
    clients = [client] if client is not None else list(server.get_clients().values())
    for c in clients:
        try:
            c.add_notification(title, body, color="red" if error else "blue",
                               auto_close_seconds=None if error else seconds,
                               with_close_button=True)
        except Exception:  # a tab that just closed
            log.debug("notification to a closed client dropped", exc_info=True)


def guarded(server: viser.ViserServer, title: str) -> Callable[[Callable[..., Any]], Callable]:
    """Decorator for GUI callbacks: an error becomes a red notification; the server goes on.

    Project errors (:class:`core.errors.ImuPanoramaError`) show their one-line message; anything
    else is logged with its traceback and shown as an internal error.
    """

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(event: Any = None, *args: Any, **kwargs: Any) -> Any:
            client = getattr(event, "client", None)
            try:
                return fn(event, *args, **kwargs)
            except ImuPanoramaError as err:
                notify(server, client, title, str(err), error=True)
            except Exception as err:  # keep serving; say what happened
                log.error("%s failed:\n%s", title, traceback.format_exc())
                notify(server, client, title, f"internal error: {type(err).__name__}: {err}",
                       error=True)
            return None

        return wrapper

    return deco


def md_table(header: list[str], rows: list[list[str]]) -> str:
    """A small markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)
