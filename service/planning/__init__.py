"""Planning: the plug-in interface every planner follows and the registry the API and benches use.

`service.planning.planners` defines the `Planner` protocol (`name`, `plan(scene, budget_s, seed) ->
PlanResult`) and the registry (`register`, `get_planner`, `planner_names`). Planners live in their own
modules (OMPL baselines in `service.baselines.ompl_planners`, the RL agents here) and are imported only
when first asked for, so importing this package pulls in neither OMPL nor torch.
"""
