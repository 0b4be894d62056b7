"""Fitting: the deferred forward model, parameterisations, losses, the loop, metrics."""
