"""Simulators: flights, sites, Doppler-level cases (and IQ-level captures)."""

from dtrack.sim.doppler import DopplerSimConfig, simulate_dopplers, write_doppler_case
from dtrack.sim.scenarios import SITES, Scenario, make_site
from dtrack.sim.trajectories import FLIGHTS, Trajectory, make_flight

__all__ = ["DopplerSimConfig", "simulate_dopplers", "write_doppler_case", "SITES", "Scenario",
           "make_site", "FLIGHTS", "Trajectory", "make_flight"]
