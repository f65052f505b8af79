"""jaxdrn: identify the dynamics of an industrial robot with Digital Recurrent Networks.

This module only re-exports; each concept lives in one private module.
"""

__version__ = "0.1.0"

# --- plant: arm, motors, uncertainty, simulation, experiments (issue 2) ---

# --- model and derivatives: DRN, RTRL, BPTT (issue 3) ---
from ._drn import DRN as DRN
from ._drn import paper_drn as paper_drn
from ._grad import jacobian as jacobian
from ._grad import loss_and_grad as loss_and_grad

# --- training, ensembles, metrics, persistence (issue 3) ---
