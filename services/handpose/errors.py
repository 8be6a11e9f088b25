"""The error both the model provisioning (`models`) and the two landmarker backends raise for a missing bundle.

It lives apart so that the backends need not import `models`, which itself loads a landmarker to check a bundle.
"""

from __future__ import annotations

from common.service import StartupError


class ModelMissingError(StartupError):
    """No hand landmarker bundle where one was looked for; the message says how to get one."""
