"""The recorder: every key of one robot into MCAP files, one run a file (``pvonav record``).

``node.py`` joins the bus and runs the process; ``writer.py`` is the writer (a
bounded queue and a writer thread, one file per run); ``schema.py`` the JSON Schemas
of the pvonav channels; ``foxglove_view.py`` the Foxglove topics written beside them;
``config.py`` the settings. What a recording holds, for ``pvonav replay`` and
``pvonav report`` to read, is :mod:`shared.recording`.
"""
