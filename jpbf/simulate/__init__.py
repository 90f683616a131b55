"""Rollouts: the pure, differentiable rollout and the host loop with its neighbour-list
sizing (`rollout`), and `run`, which writes a scene's trajectory (`runner`)."""
