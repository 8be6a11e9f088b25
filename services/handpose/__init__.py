"""handpose: MediaPipe hand landmarks, metric landmarks and the 6-DoF palm pose, published as `Hand`.

Handedness convention: `Hand.handedness` (and `HandDetection.handedness`) is the subject's ANATOMICAL hand as
seen in a NON-mirrored camera image (what a camera delivers; no selfie flip). MediaPipe Tasks already labels
un-mirrored images that way (verified on the real photos by the chirality of the world landmarks), so the label
passes through `landmarker.MEDIAPIPE_LABEL_TO_HAND` unchanged; the legacy API's selfie assumption does not apply.
If a source delivers mirrored images (some webcam drivers do), flip the image (`omnirace capture --mirror`), not
the label.

Backends (`--model-backend`): `litert` (the default) runs the bundle's two models in LiteRT on every core and tracks
the hand between frames the way MediaPipe's VIDEO mode does; `tasks` is MediaPipe Tasks' HandLandmarker itself,
which runs its CPU graph on one thread on Linux (about 1.8x slower per frame here). Tests hold the two to the
same landmarks on the real videos. Photos (`omnirace hand detect`, `gesture classify/eval`) use Tasks.

Modules: core (pure math and message building), roi (the two-stage pipeline's region geometry, pure), landmarker
(the only mediapipe import), litert (the LiteRT backend), models (bundle provisioning, `omnirace models`; it
loads a landmarker to check a bundle, so the backends take their missing-model error from errors), tools
(`omnirace hand detect`), main (service). `omnirace bench handpose` is in `tools/bench/handpose.py`.
"""
