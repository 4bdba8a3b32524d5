"""Fuzzy servo: the learning interval type-2 fuzzy visual servo of paper 002, section IV.

Kept import-light (no numpy work, no zenoh): the launcher and ``trepang --help`` import it.
"""

from shared.registry import Input, ServiceSpec

SERVICE = ServiceSpec(
    name="fuzzy_servo",
    module="services.fuzzy_servo.service",
    description="IT2 fuzzy visual servo: detections + telemetry -> cmd/servo (autonomous capture)",
    order=60,
    # Timeouts are the settings' defaults (detections/telemetry/mode_stale_s).
    inputs=(
        Input("detector/detections", "latest", timeout_s=0.6),
        Input("vehicle/telemetry", "latest", timeout_s=1.0),
        Input("control/mode", "latest", timeout_s=3.0),
        Input("capture/event", "callback", note="each capture ends the current approach"),
        Input("gaze/selection", "latest", timeout_s=2.0, optional=True,
              note="target gaze: the one organism to go for (gaze tasking); silent or none: search, acquire nothing"),
    ),
    outputs=("cmd/servo", "servo/state"),
)
