"""gesture: Hand -> Gesture with a small MLP trained on the project's own synthetic hands.

`handmodel` is the parametric 3-D hand (also used by the virtual pilot), `core` the features and the numpy
forward pass, `train` the torch training, `tools` the `omnirace gesture synth|train|eval|record|classify` commands,
`main` the service. The weights, model card and plots live in `model/`.
"""
