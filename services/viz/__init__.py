"""Recordings and a live view of a run in the Foxglove robotics tools.

:mod:`services.viz.scene` turns the stack's messages into Foxglove
well-known schemas, :mod:`services.viz.bridge` follows a run on a bus and
logs them to a Foxglove context, and ``lead record`` / ``lead view`` write
that context to an MCAP file or serve it on the Foxglove WebSocket protocol.
"""
