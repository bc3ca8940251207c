"""MARVL reward core: pure numpy (no torch, no simulator).

TDP projection and scores (``projection``), CTS gating and online calibration (``gating``), stage
tracking and the staged reward (``stages``), and checksummed calibration files (``calibration``).
"""

from __future__ import annotations

from .calibration import (
    CalibrationCorrupt,
    CalibrationError,
    CalibrationKey,
    CalibrationNotFound,
    CalibrationStale,
    load_calibration,
    read_calibration,
    save_calibration,
)
from .gating import OnlineCalibrator, cts_gate, cts_threshold
from .projection import (
    cosine,
    progress_coordinate,
    project_image,
    project_onto_direction,
    project_text,
    tdp_score,
    vlmrm_score,
)
from .stages import StageTracker, staged_reward

__all__ = [
    "CalibrationCorrupt",
    "CalibrationError",
    "CalibrationKey",
    "CalibrationNotFound",
    "CalibrationStale",
    "OnlineCalibrator",
    "StageTracker",
    "cosine",
    "cts_gate",
    "cts_threshold",
    "load_calibration",
    "progress_coordinate",
    "project_image",
    "project_onto_direction",
    "project_text",
    "read_calibration",
    "save_calibration",
    "staged_reward",
    "tdp_score",
    "vlmrm_score",
]
