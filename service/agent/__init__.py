"""The original agent (paper §3.2): observation/action conversions in the target frame T_k, the Gymnasium
environment, the scripted sanity-check policy, SAC training and the inference-side actor."""
