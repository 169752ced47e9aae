"""Training: direct gain tuning and MetaTune policy training through the adjoint."""
