"""Operator side: master daemon, sigma table and the offline sweeps that build it."""
