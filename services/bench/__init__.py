"""Whole-system measurements and fault drills: `omnirace bench e2e` (glass-to-MAVLink latency through every
service as its own process, against the same stages called directly in one process) and `omnirace bench soak`
(a long run at 30 fps: memory and queue growth of each service). `flying` holds what they and the fault tests
share: a scripted operator hand, a watch on Telemetry and Command, and a tap on the MAVLink bytes.
"""
