"""The paper's formation mathematics: pure numpy, no I/O, no clock (RECONSTRUCTION E1-E16)."""

from .law import (
    SEPARATION_AXIS,
    ControlTerms,
    agent_control,
    all_control_parts,
    all_controls,
    clip_norm,
    potential,
    saturate,
    saturate_parts,
    volume_slope,
)
from .spec import VOLUME_POTENTIALS, FormationSpec, Gains, SpecError
from .volume import regular_tetrahedron_volume, signed_volume, volume_gradients

__all__ = [
    "SEPARATION_AXIS",
    "VOLUME_POTENTIALS",
    "ControlTerms",
    "FormationSpec",
    "Gains",
    "SpecError",
    "agent_control",
    "all_control_parts",
    "all_controls",
    "clip_norm",
    "potential",
    "regular_tetrahedron_volume",
    "saturate",
    "saturate_parts",
    "signed_volume",
    "volume_gradients",
    "volume_slope",
]
