"""Policy (paper 000 sec. II.B-C, III.B): the capture task learned from the pilot's
demonstrations. The gaze encoder's 512-d bottleneck plus the depth into a two-layer LSTM, a
manoeuvre head over the 625 classes of the GMM-discretised joystick and a decision head
(servo / land); the spatial-softmax end-to-end baseline; training, offline evaluation, and
the live service that flies ``cmd/policy`` in the autonomous mode's ``policy`` controller.

Kept import-light: no torch here (``trepang --help`` and the launcher import it).
"""

from shared.registry import Input, ServiceSpec

SERVICE = ServiceSpec(
    name="policy",
    module="services.policy.service",
    description="learned capture policy (paper 000): gaze features + depth -> LSTM -> cmd/policy, landing decision",
    order=65,
    # Needs the gaze encoder, which is started on request: so is the policy
    # (`trepang up --only ... gaze_encoder policy`, compose's gaze profile).
    default=False,
    uses_torch=True,
    cli="services.policy.cli:register",
    ready_after_s=10.0,
    inputs=(
        Input("gaze/features", "latest", timeout_s=0.5,
              note="each new frame's features step the LSTM; silence longer than the timeout: neutral, then reset"),
        Input("control/mode", "latest", timeout_s=3.0, note="commands only in autonomous mode with the policy controller"),
        Input("vehicle/telemetry", "latest", timeout_s=1.0, note="the vehicle clock the commands are stamped with"),
        Input("capture/event", "callback", note="a capture ends the attempt: the LSTM starts afresh"),
    ),
    outputs=("cmd/policy", "policy/state"),
)
