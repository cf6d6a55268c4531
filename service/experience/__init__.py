"""The experience base of the paper's §3.1.2, §3.1.3 and §3.3: weighted GMMs over end-effector poses, risk cells,
experiences expressed in their source scene's target frame T_k, and similarity-based retrieval."""
