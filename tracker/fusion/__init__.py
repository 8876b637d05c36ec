"""The paper's fusion filter (Eq. 5-21): error-state Kalman filter of the source-to-sensor relation."""

from tracker.fusion.filter import FilterInputError, FusionFilter, NominalState, StepRecord, UpdateResult
from tracker.fusion.options import FilterOptions

__all__ = ["FilterInputError", "FilterOptions", "FusionFilter", "NominalState", "StepRecord", "UpdateResult"]
