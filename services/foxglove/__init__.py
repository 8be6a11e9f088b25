"""foxglove: the live relay of the bus to the Foxglove app, over Foxglove's WebSocket protocol (the Foxglove SDK),
bound to loopback; and, for `omnirace export`, the same channels written into an MCAP file.

Reads every stream and the services' liveliness; publishes nothing on the bus. `core` maps our messages to
Foxglove's message types (pure), `channels` declares them in an SDK context, `layout` builds the app's layout
(deploy/foxglove/layout.json), `main` is the bus shell and the WebSocket server.
"""
