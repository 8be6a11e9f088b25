"""The virtual pilot, the race track and the race evaluation.

`omnirace pilot` is a simulated operator: it publishes `Hand` messages as handpose would for a real hand in front
of the camera (landmarks from the gesture library's hand model, palm pose computed by handpose's own function),
performs the gesture grammar, steers towards the next gate with hand orientation and depth, and lands.
`omnirace race eval` scores a trajectory against a track; `omnirace demo` flies the whole pipeline.

A test rig, like the simulated copter: never part of a flight deployment.
"""
