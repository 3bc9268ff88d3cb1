"""The Foxglove view of a run: one contract for the viewer and the recorder.

:mod:`shared.viz.convert` turns pvonav messages into Foxglove schema messages;
:mod:`shared.viz.channels` names every Foxglove channel (topic, schema, encoding)
and converts a message stream to them (:class:`shared.viz.channels.Scene`). The
viewer serves these channels over its WebSocket, the recorder writes them into a
run's MCAP file: both import them from here, not from each other.

Both modules need the optional ``foxglove-sdk`` (``pvonav[viz]``); this package
alone does not, so :func:`foxglove_available` answers without it.
"""

from __future__ import annotations

import importlib.util

__all__ = ["foxglove_available"]


def foxglove_available() -> bool:
    """Whether the optional ``foxglove-sdk`` is installed."""
    return importlib.util.find_spec("foxglove") is not None
