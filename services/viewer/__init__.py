"""The viewer: a live Foxglove view (and MCAP recording) of one robot's stack.

An optional extra (``pvonav[viz]``, the ``foxglove-sdk`` package):
``channels.py`` holds the pure conversions from pvonav messages to Foxglove
schema messages; ``node.py`` wires them to the bus, the WebSocket server and
the MCAP writer. Nothing else in the stack imports it.
"""
