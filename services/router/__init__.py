"""A Zenoh router for deployments across machines: clients connect to it at fixed endpoints."""
