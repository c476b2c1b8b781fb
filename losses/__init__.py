"""Training objectives: the weighted closed-loop Laplace NLL (paper Eq. 1)."""

from rectify.losses.nll import ClosedLoopNLL, best_mode, laplace_nll, loss_input

__all__ = ["ClosedLoopNLL", "best_mode", "laplace_nll", "loss_input"]
