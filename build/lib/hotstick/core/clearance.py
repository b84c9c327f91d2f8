"""Minimum approach distance (MAD) of a conductive object to an energized part, by voltage class.

Source: 29 CFR 1910.269 Table R-6, "AC live-line work minimum approach distance", phase-to-ground
exposure, for work at 900 m (3,000 ft) elevation or less, as revised by the 2014 final rule
(79 FR 20316, 11 April 2014; in force since 1 April 2015). Above 900 m the table's altitude
correction factor (Table R-5) multiplies these values; `altitude_correction` is left to the user.

The superseded pre-2014 table (OSHA's eTool still shows it) gave 0.64 m up to 15 kV, 0.72 m for
15.1-36 kV and 0.77 m for 36.1-46 kV; every value below is at least as large, so the current table
is also the conservative choice. Distances are surface to surface: the conductive arm's capsule to
the conductor's capsule.
"""

from __future__ import annotations

from dataclasses import dataclass

TABLE_SOURCE = "29 CFR 1910.269 Table R-6 (2014), phase-to-ground, elevation <= 900 m"


@dataclass(frozen=True)
class VoltageClass:
    """A row of the table: nominal phase-to-phase voltage range and its MAD."""

    min_kv: float
    max_kv: float
    phase_to_ground_m: float
    phase_to_phase_m: float


MAD_TABLE: tuple[VoltageClass, ...] = (
    VoltageClass(0.301, 0.750, 0.33, 0.33),
    VoltageClass(0.751, 5.0, 0.63, 0.63),
    VoltageClass(5.1, 15.0, 0.65, 0.68),
    VoltageClass(15.1, 36.0, 0.77, 0.89),
    VoltageClass(36.1, 46.0, 0.84, 0.99),
    VoltageClass(46.1, 72.5, 1.00, 1.20),
)
"""Table R-6 up to 72.5 kV. Rows are closed ranges as the table prints them; a voltage between two
rows (e.g. 15.05 kV) takes the higher row, which is the conservative reading."""


class ClearanceError(ValueError):
    """A voltage outside the table."""


def minimum_approach_distance_m(voltage_kv: float, *, phase_to_phase: bool = False) -> float:
    """The MAD for a nominal phase-to-phase voltage in kV; refuses voltages the table does not cover."""
    if not voltage_kv > 0.0:
        raise ClearanceError(f"voltage_kv = {voltage_kv!r}: must be a positive number of kV")
    for row in MAD_TABLE:
        if voltage_kv <= row.max_kv:
            return row.phase_to_phase_m if phase_to_phase else row.phase_to_ground_m
    raise ClearanceError(
        f"voltage_kv = {voltage_kv}: above the {MAD_TABLE[-1].max_kv} kV the table covers; "
        "give clearance_m explicitly from an engineering analysis"
    )
