"""The simulated ArduCopter: a MAVLink endpoint that flies a point-mass copter like ArduCopter 4.7 SITL does."""
