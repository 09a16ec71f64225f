"""ALVA closed-loop trainer: IQL on language-conditioned tasks, rewarded by an evaluator."""
