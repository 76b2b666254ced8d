"""ccmbrl.envs: pixel-observation wrappers, fast renderers, state samplers and registration."""
