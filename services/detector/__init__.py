"""Organism detector (paper 002 sec. III): VOC data, R-FCN / improved R-FCN / real-time
CenterNet models, training, VOC evaluation by class and size, and the bus service.

Kept import-light: no torch here (``trepang --help`` and the launcher import it).
"""

from shared.registry import Input, ServiceSpec

SERVICE = ServiceSpec(
    name="detector",
    module="services.detector.service",
    description="organism detector on the forward camera (detections, crop requests; N processes share frames)",
    order=30,
    uses_torch=True,
    cli="services.detector.cli:register",
    ready_after_s=10.0,
    inputs=(
        Input("camera/forward", "latest", note="one pending frame: a newer one replaces it before inference"),
        Input("stats", "callback", note="the other detector instances' stats, to share frames between them"),
    ),
    outputs=("detector/detections",),
    serves=("detector/detect_crop",),
    watches=("detector",),   # the other detector instances, to share frames between them
)
