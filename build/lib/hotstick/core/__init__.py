"""Contracts every stage reads: robot, clearance, scenario, geometry, kinematics, observation.

Imports only numpy and casadi (see DESIGN.md's import table).
"""
