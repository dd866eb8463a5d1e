"""The operator demonstrator: an agent that decides only from what the paper's teleoperator saw."""
