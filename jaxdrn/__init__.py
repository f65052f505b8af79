"""jaxdrn: identify the dynamics of an industrial robot with Digital Recurrent Networks.

This module only re-exports; each concept lives in one private module.
"""

# ruff: noqa: I001 -- imports are grouped in the sections below (one per issue), not sorted.

__version__ = "0.1.0"

# --- plant: arm, motors, uncertainty, simulation, experiments (issue 2) ---

# --- model and derivatives: DRN, RTRL, BPTT (issue 3) ---
from ._drn import DRN as DRN
from ._drn import paper_drn as paper_drn
from ._grad import jacobian as jacobian
from ._grad import loss_and_grad as loss_and_grad

# --- training, ensembles, metrics, persistence (issue 3) ---
from ._ensemble import EnsembleResult as EnsembleResult
from ._ensemble import fit_ensemble as fit_ensemble
from ._ensemble import init_ensemble as init_ensemble
from ._io import load_model as load_model
from ._io import save_model as save_model
from ._metrics import evaluate as evaluate
from ._metrics import metrics as metrics
from ._train import FitResult as FitResult
from ._train import fit as fit
