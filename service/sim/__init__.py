"""PyBullet world: kinematics, collision, virtual execution, reward and the contract's checker."""
