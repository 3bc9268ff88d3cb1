"""The viewer: a live Foxglove view (and MCAP recording) of one robot's stack.

An optional extra (``pvonav[viz]``, the ``foxglove-sdk`` package): the
conversions from pvonav messages to Foxglove channels are the recorder's too,
so they live in :mod:`shared.viz`; ``collision_map.py`` holds the viewer's own
(the collision probability over velocities), ``config.py`` its options and
``node.py`` wires them to the bus, the WebSocket server and the MCAP writer.
"""
