"""The uBot's six sensorimotor abstractions as plain data: named column views of "observation".

Layout of the 19 columns of ``observation`` (float32)::

    0  1   torso-purple     distance (m), angle (rad, left positive) from the torso to the marker
    2  3   torso-orange
    4  5   torso-yellow
    6  7  8   endpoint-purple  marker minus hand, torso frame (dx forward, dy left, dz up; m)
    9 10 11   endpoint-orange
   12 13 14   endpoint-yellow
   15      motor abstraction engaged by the last action (0 = base drive, 1 = hand end-point)
   16 17 18   purple / orange / yellow measured at the last 8 Hz tick (1.0 or 0.0)

"purple" is the door marker until the door has swung wide open, then the panel marker.
Bounds scale a column to [0, 1]. They are set so that the range an abstraction covers while its
motor abstraction is engaged sits in the middle of [0, 1], where an order-1 Fourier feature
cos(pi x) is nearly linear: torso distances span [-1, 5] m (the task sees markers at 0.5-3.6 m;
an unseen marker reads 4 m), angles the field of view (a feature only updates while its marker is
in view), hand-to-marker differences the hand's workspace. Endpoint columns leave their bounds
while the base drives (the marker is metres away); clip when scaling.
"""
from __future__ import annotations

import math

__all__ = ["ABSTRACTIONS", "MARKERS", "MOTOR_COL", "VISIBLE_COLS", "OBS_DIM", "FEATURE_DIM", "MOTORS", "abstraction"]

MARKERS = ("purple", "orange", "yellow")
MOTORS = ("base", "hand")  # motor abstraction 0 and 1
FEATURE_DIM = 15
MOTOR_COL = 15
VISIBLE_COLS = (16, 17, 18)
OBS_DIM = 19

_HALF_FOV = math.radians(40.0)
_TORSO_LOW, _TORSO_HIGH = [-1.0, -_HALF_FOV], [5.0, _HALF_FOV]
_END_LOW, _END_HIGH = [-0.5, -0.75, -0.75], [1.0, 0.75, 0.75]

ABSTRACTIONS: list[dict] = [
    *(
        {"name": f"torso-{m}", "columns": [2 * i, 2 * i + 1], "low": list(_TORSO_LOW), "high": list(_TORSO_HIGH), "motor": 0}
        for i, m in enumerate(MARKERS)
    ),
    *(
        {"name": f"endpoint-{m}", "columns": [6 + 3 * i, 7 + 3 * i, 8 + 3 * i], "low": list(_END_LOW), "high": list(_END_HIGH), "motor": 1}
        for i, m in enumerate(MARKERS)
    ),
]


def abstraction(name: str) -> dict:
    """The abstraction with this name (e.g. "torso-orange")."""
    for a in ABSTRACTIONS:
        if a["name"] == name:
            return a
    raise KeyError(name)
