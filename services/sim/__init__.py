"""The simulated ArduCopter: a MAVLink endpoint that flies a point-mass copter like ArduCopter 4.7 SITL does.

A stand-in for the autopilot in tests, the demo and the benchmarks; never part of a flight deployment.
"""
