"""ccmbrl.agents: the MPC agent on Stable-Baselines3's ``BaseAlgorithm`` API."""
