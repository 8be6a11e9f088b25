"""The remote-controller baseline: a gamepad or an RC transmitter in USB joystick mode flies the drone through
flightlink's LOITER RC override, as the paper's baseline did."""
