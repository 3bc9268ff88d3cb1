"""The Foxglove view of a recording: the viewer's topics (``/pvonav/grid`` ``foxglove.Grid``,
``/pvonav/scan`` ``foxglove.LaserScan``, ``/pvonav/pose`` ``foxglove.PoseInFrame``,
``/pvonav/tf`` ``foxglove.FrameTransform``, ``/pvonav/velocity_field`` and ``/pvonav/goal``
``foxglove.SceneUpdate``, ``/pvonav/route`` ``foxglove.PosesInFrame``, ``/pvonav/log``
``foxglove.Log``; protobuf with the SDK's schemas, and JSON ``/pvonav/supervisor_state``,
``/pvonav/proposal``, ``/pvonav/nav_status``), converted by the same
:class:`shared.viz.channels.Scene` the viewer serves and written beside the pvonav
channels, so that Foxglove and Lichtblick open the file.

Not written: the viewer's trajectory (the path is ``/pvonav/pose``'s history in a 3D
panel) and its collision map (``pvonav report`` recomputes it). They need the optional
foxglove-sdk (``pvonav[viz]``).
"""

from __future__ import annotations

from collections import Counter

from mcap.writer import Writer

from shared.keys import Keys
from shared.messages import (
    Goal,
    GridMsg,
    LaserScan,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
    decode,
)
from shared.viz import foxglove_available

__all__ = ["FoxgloveTopics", "foxglove_available"]


class FoxgloveTopics:
    """The Foxglove view of one run (:class:`shared.viz.channels.Scene`, the viewer's
    conversion too), written into the run's file beside the pvonav channels."""

    def __init__(self, writer: Writer, *, keys: Keys) -> None:
        from shared.viz import channels  # noqa: PLC0415  # foxglove-sdk: optional

        self._conv = channels
        self._scene = channels.Scene()
        self._writer = writer
        self._types: dict[str, type[Message]] = {
            keys.odometry: Odometry,
            keys.scan: LaserScan,
            keys.grid: GridMsg,
            keys.route: RouteMsg,
            keys.proposal: Proposal,
            keys.supervisor_state: SupervisorState,
            keys.nav_status: NavStatus,
            keys.goal: Goal,
        }
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[tuple[str, str], int] = {}
        self._sequences: Counter[str] = Counter()

    def _channel_id(self, name: str) -> int:
        channel_id = self._channel_ids.get(name)
        if channel_id is None:
            c = self._conv.CHANNELS[name]
            schema_key = (c.schema_name, c.schema_encoding)
            schema_id = self._schema_ids.get(schema_key)
            if schema_id is None:
                schema_id = self._schema_ids[schema_key] = self._writer.register_schema(
                    name=c.schema_name, encoding=c.schema_encoding, data=c.schema_data
                )
            channel_id = self._channel_ids[name] = self._writer.register_channel(
                topic=c.topic, message_encoding=c.message_encoding, schema_id=schema_id
            )
        return channel_id

    def write(self, key: str, payload: bytes, *, log_time_ns: int) -> int | None:
        """Write the Foxglove messages of one sample: how many; None if it could not be read."""
        message_type = self._types.get(key)
        if message_type is None:
            return 0
        try:
            # A CodecError (a ValueError) for a bad message; what the SDK refuses to build
            # (a ValueError or OverflowError) must not cost the pvonav channels either.
            outs = [
                (out.channel, out.payload())
                for out in self._scene.convert(decode(message_type, payload))
            ]
        except (ValueError, OverflowError):
            return None
        for name, data in outs:
            self._writer.add_message(
                channel_id=self._channel_id(name),
                log_time=log_time_ns,
                publish_time=log_time_ns,
                data=data,
                sequence=self._sequences[name],
            )
            self._sequences[name] += 1
        return len(outs)
