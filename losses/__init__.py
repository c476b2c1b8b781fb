"""Training objectives: the weighted closed-loop Laplace NLL (paper Eq. 1)."""

from rectify.losses.nll import ClosedLoopNLL, best_mode, laplace_nll

__all__ = ["ClosedLoopNLL", "best_mode", "laplace_nll"]
