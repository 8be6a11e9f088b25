"""dashboard: the operator's live web page, served over HTTP with a WebSocket (aiohttp), bound to loopback.

Reads every stream, the services' liveliness and their status queryables; publishes `command/console` only
when the operator presses HOVER or LAND on the page. `core` is the pure state and per-page pacing, `main` the
bus shell and the web server, `static/` the page (plain HTML, CSS and JavaScript, nothing fetched from
elsewhere).
"""
