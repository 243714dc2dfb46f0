"""Model layer: the actor-critic network, its configs, and model files with their cards."""
