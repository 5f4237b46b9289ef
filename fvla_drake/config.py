"""Every number of the project, once, with its unit and source.

Modules import their numbers from here; the dataclasses are the typed configuration that the
CLIs and YAML files fill in. See docs/conventions.md for frames and the data contract.
"""

from __future__ import annotations

from dataclasses import dataclass

# --- the data contract (docs/conventions.md) --------------------------------------------
CAMERA_NAMES: tuple[str, ...] = ("left", "right", "wrist")
"""Two static third-person views (RealSense D455 in the paper) and one wrist view (D435)."""

STATE_DIM = 8
"""observation.state = [p_WE (3), q_WE wxyz (4), gripper opening m (1)]."""

FORCE_DIM = 6
"""[fx, fy, fz, tx, ty, tz] in the sensor frame S, N and Nm."""

ACTION_DIM = 14
"""[dp (3 pos + 4 quat wxyz); target contact wrench (6); gripper opening target (1)]."""

CHUNK_SIZE = 30
"""Action horizon H: the paper's chunk size (appendix C: 'chunk size of 30')."""

FORCE_SCALE: tuple[float, ...] = (100.0, 100.0, 100.0, 15.0, 15.0, 15.0)
"""The paper's normalisation (appendix B): forces by 100 N, torques by 15 Nm."""

GRIPPER_MAX_OPENING_M = 0.095
"""AG-95 stroke, 0-95 mm (DH Robotics data sheet; reference/rizon4s.md)."""


@dataclass(frozen=True)
class Rates:
    """Rates of every clocked part of the loop, in Hz."""

    plant_hz: float = 1000.0
    """Plant discrete step and the torque controller: Rizon arms take torques at 1 kHz."""
    ft_sensor_hz: float = 300.0
    """The paper's F/T sensor rate (section 4, hardware set-up)."""
    frame_hz: float = 10.0
    """Camera, dataset-frame and action-step rate. H = 30 steps at 10 Hz span 3 s: one subtask
    phase, as the paper's chunk of 30 does in its ~500-frame real episodes."""

    @property
    def time_step(self) -> float:
        return 1.0 / self.plant_hz

    @property
    def force_samples_per_frame(self) -> int:
        return int(round(self.ft_sensor_hz / self.frame_hz))


RATES = Rates()
