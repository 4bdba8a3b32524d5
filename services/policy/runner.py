"""The gaze policy one step at a time: what the live service and the closed-loop evaluation run.

The LSTM learned from demonstrations sampled at the dataset's rate (``fps`` in the checkpoint,
33 Hz as paper 000 aligned them), each step holding the newest camera frame's features. Live,
features arrive at the camera's rate (15 Hz); :meth:`PolicyRunner.observe` steps the LSTM as
the export did: for a frame ``dt`` after the previous one it takes ``round(dt * fps)`` steps,
the earlier ones on the previous features (which those ticks held), the last on the new, so
the LSTM sees the time it learned in, and its command answers the newest frame at once.

The landing decision (paper 000's decision head, 0 servo / 1 land) is latched with
hysteresis (:class:`LandingConfig`): landing starts when P(land) stays above ``enter_p`` for
``enter_steps`` steps and ends when it stays below ``leave_p`` for ``leave_steps``. While
landing the pump runs and the heave is at least the descent (``descend_heave``): "landing
decision -> descend and pump". The manoeuvre head drives the other axes all along: a target
pushed out of view does not end the attempt, the LSTM keeps driving (paper 000's property).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.policy.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint


@dataclass(frozen=True)
class LandingConfig:
    enter_p: float = 0.6
    enter_steps: int = 3
    leave_p: float = 0.3
    leave_steps: int = 10
    descend_heave: float = -0.4      # the scripted pilot's descent stick
    max_catchup_steps: int = 33      # a gap longer than this many steps restarts the LSTM


@dataclass(frozen=True)
class PolicyOutput:
    surge: float
    sway: float
    heave: float
    yaw: float
    pump: bool
    landing: bool
    p_land: float
    command_class: int
    steps: int                       # LSTM steps taken for this observation


@contextmanager
def torch_lstm_kernels():
    """Run the LSTM on torch's own CPU kernels rather than oneDNN's: oneDNN repacks the weights
    on every call, 10 ms a step of the 2 x 513 LSTM at batch 1 on one core against 1 ms (the same
    numbers to 1e-5). The switch is process-wide, so it is turned off only around the step and
    put back (``mkldnn.flags()`` would do the same but warns about TF32 on every call)."""
    enabled = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = enabled


class PolicyRunner:
    """A loaded gaze policy with its LSTM state."""

    def __init__(self, path: Path, landing: LandingConfig | None = None) -> None:
        ckpt = load_checkpoint(path)
        self.model, self.classes, self.depth = model_from_checkpoint(ckpt)
        if self.model.cfg.encoder != "gaze":
            raise CheckpointError(f"{path} is a {self.model.cfg.encoder} policy: the live policy runs on the gaze "
                                  "encoder's features (a gaze policy)")
        self.fps = float(ckpt.get("fps", 33.0))
        self.name = f"{Path(path).name} (epoch {int(ckpt.get('epoch', 0))})"
        self.encoder = ckpt.get("gaze_encoder", {})
        self.landing_cfg = landing or LandingConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the past: a new attempt (the mode entered, features that stopped)."""
        self.state = None
        self.origin_t: float | None = None    # the first frame's time since the reset: tick 0
        self.ticks = 0                         # LSTM steps taken since the reset
        self.last_t: float | None = None
        self.last_input: torch.Tensor | None = None
        self.landing = False
        self._run = 0

    def _input(self, features: np.ndarray, depth_m: float) -> torch.Tensor:
        f = np.asarray(features, np.float32).reshape(-1)
        if f.shape[0] != self.model.cfg.feature_dim:
            raise ValueError(f"{f.shape[0]} features, the policy reads {self.model.cfg.feature_dim}")
        if not np.all(np.isfinite(f)) or not np.isfinite(depth_m):
            raise ValueError("features or depth not finite")
        x = np.concatenate([f, [float(self.depth.normalise(depth_m))]]).astype(np.float32)
        return torch.from_numpy(x).view(1, 1, -1)

    def steps_for(self, t_s: float) -> int:
        """The dataset's ticks from the previous frame up to this one, counted from the first
        frame (rounding each gap apart would take 2 steps a frame at 15 Hz into 33 Hz: 30 a
        second), at least one (the newest frame is answered) and at most the catch-up limit."""
        if self.origin_t is None:
            return 1
        due = int(round((t_s - self.origin_t) * self.fps)) + 1 - self.ticks
        return int(np.clip(due, 1, self.landing_cfg.max_catchup_steps))

    @torch.no_grad()
    def observe(self, t_s: float, features: np.ndarray, depth_m: float) -> PolicyOutput:
        """One new frame's features at time ``t_s`` (s, the vehicle's clock)."""
        x = self._input(features, depth_m)
        if self.last_t is not None and (t_s - self.last_t) * self.fps > self.landing_cfg.max_catchup_steps:
            self.reset()
        steps = self.steps_for(t_s)
        if self.origin_t is None:
            self.origin_t = t_s
        self.ticks += steps
        held = [self.last_input] * (steps - 1) if self.last_input is not None else []
        sequence = torch.cat(held + [x], dim=1)
        with torch_lstm_kernels():
            man, dec, self.state = self.model(sequence, self.state)
        self.last_t, self.last_input = t_s, x
        p_land = torch.softmax(dec[0], -1)[:, 1].numpy()
        for p in p_land:
            self._latch(float(p))
        cls = int(man[0, -1].argmax())
        surge, sway, heave, yaw = (float(v) for v in self.classes.decode(np.array([cls]))[0])
        if self.landing:
            heave = min(heave, self.landing_cfg.descend_heave)
        return PolicyOutput(surge, sway, heave, yaw, self.landing, self.landing, float(p_land[-1]), cls, steps)

    def _latch(self, p: float) -> None:
        c = self.landing_cfg
        towards = p < c.leave_p if self.landing else p > c.enter_p
        self._run = self._run + 1 if towards else 0
        if self._run >= (c.leave_steps if self.landing else c.enter_steps):
            self.landing, self._run = not self.landing, 0
