"""Simulated building for Robot-Relay: scenarios, cameras, physics, rendering, truth.

Pure logic with no transport; :class:`edge.sim.world.World` is the entry point.
"""
