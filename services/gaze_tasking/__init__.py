"""Gaze tasking (paper 001 on the ROV): look at an organism and it is selected for the capture;
look at a spot on the seabed and it becomes a waypoint. Fixation -> crop -> cross-checked box ->
selection kept on track; range from the box (eq. 21) and the seabed ray; the gaze ray (eq. 22)
to the seabed. A lean process: no torch (the detector answers the crops).

Kept import-light (no numpy work, no zenoh): the launcher and ``trepang --help`` import it.
"""

from shared.registry import Input, ServiceSpec

SERVICE = ServiceSpec(
    name="gaze_tasking",
    module="services.gaze_tasking.service",
    description="gaze tasking (paper 001): fixations -> crop detection -> the selected organism; gaze waypoints",
    order=45,
    # It needs a gaze tracker, which is started on request: so is gaze tasking
    # (`trepang up --only ... gaze_tracker gaze_tasking`, compose's sim and gaze profiles).
    default=False,
    inputs=(
        Input("gaze/fixation", "callback", note="an onset asks the detector for a crop around the gaze; a close "
                                                "ends the look"),
        Input("gaze/sample", "callback", note="their stamps say when a look has lasted long enough to select"),
        Input("camera/forward", "callback", note="the newest frame's JPEG, to cut the crop from (not decoded "
                                                 "until a fixation needs it)"),
        Input("detector/detections", "callback", note="each frame's boxes keep the selection on track"),
        Input("vehicle/telemetry", "latest", timeout_s=1.0,
              note="attitude, depth, the DVL's altitude and position: range and waypoints"),
        Input("servo/state", "latest", timeout_s=1.0, optional=True,
              note="a capture run going for the selection; the servo's seabed estimate without a DVL"),
        Input("capture/event", "callback", note="a capture of the selection ends it"),
    ),
    outputs=("gaze/selection", "gaze/waypoint"),
    serves=("tasking/control",),
    calls=("detector/detect_crop",),
)
