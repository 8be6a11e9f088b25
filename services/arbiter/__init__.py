"""arbiter: the gesture grammar, continuous 6-DoF CONTROL flying and the safety rules.

Reads `hand`, `gesture`, `telemetry` and the perception services' liveliness; publishes `command` at a steady
rate. `core` is the pure state machine, `grammar` the data-driven gesture table, `control` the pose-to-velocity
mapping, `main` the bus shell.
"""
