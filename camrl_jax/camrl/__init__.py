"""CAMRL's own pieces: the differentiable ranking of Eq. 15 and the Frank–Wolfe solver of Eq. 6."""

from camrl_jax.camrl.frank_wolfe import frank_wolfe, frank_wolfe_trace, l1_ball_lmo
from camrl_jax.camrl.ranking import hard_rank, sigma_d, soft_rank

__all__ = [
    "frank_wolfe",
    "frank_wolfe_trace",
    "hard_rank",
    "l1_ball_lmo",
    "sigma_d",
    "soft_rank",
]
