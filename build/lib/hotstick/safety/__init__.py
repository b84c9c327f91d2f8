"""Clearance constraints, the OSQP safety filter, Ruckig smoothing and the independent monitor."""
