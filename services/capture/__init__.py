"""capture: frames from a RealSense, a webcam, a video, a RealSense recording, an image folder or a synthetic
source, published latest-only as `Frame` (colour as raw BGR or JPEG, aligned depth when there is one, intrinsics).

Modules: core (pure: source parsing, pacing, frame building, rate statistics), sources (the `FrameSource`
implementations; the RealSense ones need `pyrealsense2`, which needs Debian's `libusb-1.0-0`), main (service).
"""
