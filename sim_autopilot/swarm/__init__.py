"""Swarm simulation: scenarios, the SITL launcher, shared metrics and plots (`swarm-sim`)."""
