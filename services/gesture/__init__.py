"""gesture: Hand -> Gesture with a small MLP trained on the project's own synthetic hands.

`handmodel` is the parametric 3-D hand (also used by the virtual pilot), `core` the features and the numpy
forward pass, `train` the torch training, `main` the service; the `omnirace gesture
synth|train|eval|record|classify` commands are in `tools/gesture.py`. The weights, model card and plots live in
`model/`.
"""
