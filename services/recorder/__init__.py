"""Recorder: every bus topic to MCAP (Foxglove-ready), replay onto the bus, export to training datasets."""

from shared.registry import EVERY_TOPIC, Input, ServiceSpec

SERVICE = ServiceSpec(
    name="recorder",
    module="services.recorder.service",
    description="MCAP recorder (start/stop from the control plane or `trepang record`), replay, dataset export",
    order=80,
    cli="services.recorder.cli:register",
    inputs=(Input(EVERY_TOPIC, "callback", note="raw bytes of every topic while recording, unvalidated"),),
    outputs=("recorder/status",),
    serves=("recorder/control",),
)
