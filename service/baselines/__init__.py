"""Baseline planners the RL agents are compared with (paper §4.1): OMPL's sampling-based planners in the
robot's joint space (`service.baselines.ompl_planners`), registered as ``ompl:<algorithm>``."""
