"""Mechanisms (bodies, constraints, inputs) and the generic Lagrangian reduction."""
