"""flightlink: the MAVLink bridge between the bus (Command in, Telemetry out) and an ArduPilot autopilot."""
