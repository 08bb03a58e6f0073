"""The paper's formation mathematics: pure numpy, no I/O, no clock (RECONSTRUCTION E1-E16)."""

from .batch import BatchResult, Trajectory, mirror_start, random_starts, simulate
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
from .recheck import E14Bound, RecheckResult, e14_bound, recheck_run, recheck_runs, runs_to_recheck
from .spec import VOLUME_POTENTIALS, FormationSpec, Gains, SpecError
from .validation import ValidationReport, realise, validate
from .volume import regular_tetrahedron_volume, signed_volume, volume_gradients

__all__ = [
    "BatchResult",
    "E14Bound",
    "RecheckResult",
    "e14_bound",
    "recheck_run",
    "recheck_runs",
    "runs_to_recheck",
    "Trajectory",
    "mirror_start",
    "random_starts",
    "simulate",
    "SEPARATION_AXIS",
    "VOLUME_POTENTIALS",
    "ControlTerms",
    "FormationSpec",
    "Gains",
    "SpecError",
    "ValidationReport",
    "agent_control",
    "all_control_parts",
    "all_controls",
    "clip_norm",
    "potential",
    "realise",
    "regular_tetrahedron_volume",
    "saturate",
    "saturate_parts",
    "signed_volume",
    "validate",
    "volume_gradients",
    "volume_slope",
]
