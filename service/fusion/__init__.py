"""Policy reconstruction (paper §3.4): fusing the actor's action with a retrieved experience's, step by step.

`service.fusion.reconstruct` holds the pieces (positive fusion weights, action fusion with SLERP, experience
actions from a risk cell's GMMs, the rejection loop) and `reconstruct_action`, one augment-agent step.
The planner built on it is `service.planning.augment.AugmentPlanner`.
"""
from service.fusion.reconstruct import (  # noqa: F401
    EPSILON,
    TAU,
    Candidate,
    FusionParams,
    Outcome,
    Reconstruction,
    Source,
    evaluate_action,
    experience_action,
    fuse,
    positive_weights,
    reconstruct_action,
    rejection_loop,
    slerp_parameter,
    transition_reward,
)
