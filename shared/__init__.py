"""Contracts shared by every pvonav service: geometry, units, scenarios, messages."""
