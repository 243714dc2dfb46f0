"""GA3C training: agents, predictor, trainer and the server that runs them (NVlabs GA3C's roles)."""
