"""Trials in simulation: services in lockstep, the paper's experiments and their report."""
