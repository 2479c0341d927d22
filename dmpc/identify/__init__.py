"""Models identified from data (``dmpc identify``) and the experiment that makes such data (``dmpc excite``).

``identify(scenario_path, data_path, ...)`` fits each room's physical parameters (``dmpc.identify.model``)
to a data file (``dmpc.identify.data``) zone by zone (``dmpc.identify.fit``), and writes a scenario that
``extends`` the original with the fitted values and a report (``dmpc.identify.report``).
"""

from __future__ import annotations

from .data import IdentificationData, IdentificationDataError, read_identification_data
from .fit import RoomFit, fit_room
from .model import PARAMETER_NAMES, PARAMETERS, ParametricZoneModel, scenario_with_factors
from .report import Identification, identify

__all__ = [
    "PARAMETERS",
    "PARAMETER_NAMES",
    "Identification",
    "IdentificationData",
    "IdentificationDataError",
    "ParametricZoneModel",
    "RoomFit",
    "fit_room",
    "identify",
    "read_identification_data",
    "scenario_with_factors",
]
