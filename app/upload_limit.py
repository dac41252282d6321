"""Bound what viser buffers for an upload, before the bytes arrive.

viser (1.1) keeps every part of an upload in memory until the last one arrives, with no size
limit of its own (one websocket message may be up to 50 MB; a transfer may have any number of
them), and only then calls the button's ``on_upload``. The app's own checks
(:func:`app.dataset.load_uploaded`) therefore ran after the whole file was in memory.

:func:`limit_uploads` wraps viser's two upload handlers on the server's websocket interface:

* ``FileTransferStartUpload``: a transfer whose *declared* size is above the limit (or that
  announces implausibly many parts for its size, or would take this tab's uploads in flight
  above the limit) is refused at once: nothing is buffered and every part that follows is
  dropped unread by viser (it no longer knows the transfer);
* ``FileTransferPart``: a client that sends more bytes than it declared has its transfer
  dropped, so what is buffered never exceeds the declared (accepted) size.

The browser still streams the file's parts (it does not wait for acknowledgements), but the
server discards them one by one, so its memory stays bounded by the limit. The uploading tab
gets one acknowledgement that ends its progress spinner and re-enables the button, and the
``on_refused`` callback (the app shows a red notification naming the file).

This reaches into viser's private upload state (``GuiApi._current_file_upload_states`` and its
handlers); ``tests/test_reliability_server.py`` checks it over the wire, so a viser upgrade that
changes them fails there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import viser
from viser import _messages as vm

#: Smallest mean part size accepted, bytes (the viser page sends 512 KiB parts): bounds the
#: per-part bookkeeping a client can make the server hold for a small declared size.
MIN_MEAN_PART_BYTES = 1024

#: ``on_refused(client or None, filename, reason)``.
RefusedCallback = Callable[[Any, str, str], None]


def limit_uploads(server: viser.ViserServer, limit_bytes: int,
                  on_refused: RefusedCallback) -> None:
    """Refuse uploads above ``limit_bytes`` (declared size) before viser buffers them.

    Args:
        server: the running server whose (server-wide) upload buttons are guarded.
        limit_bytes: largest accepted upload, bytes.
        on_refused: called from viser's event loop with the client handle (None if it left),
            the file name and a one-line reason; must not block.
    """
    gui: Any = server.gui
    iface = gui._websock_interface
    states: dict[str, dict[str, Any]] = gui._current_file_upload_states
    start_upload = gui._handle_file_transfer_start
    upload_part = gui._handle_file_transfer_part
    limit = int(limit_bytes)

    def refuse(client_id: Any, component: str | None, transfer: str, filename: str,
               reason: str) -> None:
        client = server.get_clients().get(client_id)
        if client is not None:
            # Ends the page's progress notification and re-enables its button.
            ack = vm.FileTransferPartAck(source_component_uuid=component,
                                         transfer_uuid=transfer, transferred_bytes=0,
                                         total_bytes=0)
            client._websock_connection.queue_message(ack)
        on_refused(client, filename, reason)

    def on_start(client_id: Any, message: vm.FileTransferStartUpload) -> None:
        size, parts = int(message.size_bytes), int(message.part_count)
        in_flight = sum(int(s["total_bytes"]) for s in states.values()
                        if s.get("client_id") == client_id)
        reason = None
        if size > limit:
            reason = (f"upload is {size / 1e6:.1f} MB, above the {limit / 1e6:.1f} MB limit "
                      "(refused before transfer)")
        elif size < 0 or parts < 0 or parts > size // MIN_MEAN_PART_BYTES + 1:
            reason = f"malformed upload ({parts} parts for {size} bytes)"
        elif in_flight + size > limit:
            reason = (f"another upload from this tab is still in progress; together they "
                      f"would be above the {limit / 1e6:.1f} MB limit")
        if reason is not None:
            refuse(client_id, message.source_component_uuid, message.transfer_uuid,
                   message.filename, reason)
            return
        start_upload(client_id, message)

    def on_part(client_id: Any, message: vm.FileTransferPart) -> None:
        state = states.get(message.transfer_uuid)
        if state is None:
            return  # refused or unknown: dropped unread
        if int(state["transferred_bytes"]) + len(message.content) > int(state["total_bytes"]):
            states.pop(message.transfer_uuid, None)
            refuse(client_id, message.source_component_uuid, message.transfer_uuid,
                   str(state["filename"]), "the client sent more bytes than it declared")
            return
        upload_part(client_id, message)

    iface.unregister_handler(vm.FileTransferStartUpload, start_upload)
    iface.unregister_handler(vm.FileTransferPart, upload_part)
    iface.register_handler(vm.FileTransferStartUpload, on_start)
    iface.register_handler(vm.FileTransferPart, on_part)
