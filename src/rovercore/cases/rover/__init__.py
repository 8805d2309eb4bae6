"""The rover case study: an MPC expert, its NN imitation, their BRTs, Monte Carlo and
falsification baselines, counterexamples and the lights-on policy."""

from .case import (GOAL, OBSTACLES, OUTSIDE, STARTS, RoverConfig, contacts, failure, goal_step, lights_policy,
                   lights_unit, mpc_table, nn_policy, perfect_estimation_mission, quick, run, simulate_lights)

__all__ = ["RoverConfig", "run", "quick", "mpc_table", "nn_policy", "failure", "GOAL", "OBSTACLES", "STARTS",
           "OUTSIDE", "lights_policy", "lights_unit", "simulate_lights", "perfect_estimation_mission", "contacts",
           "goal_step"]
