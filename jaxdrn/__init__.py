"""jaxdrn: identify the dynamics of an industrial robot with Digital Recurrent Networks.

This module only re-exports; each concept lives in one private module.
"""

# ruff: noqa: I001 -- imports are grouped in the sections below (one per layer), not sorted.

from ._version import __version__ as __version__

# --- plant: arm, motors, uncertainty, simulation, experiments ---
from ._arm import ArmParams as ArmParams
from ._arm import coriolis as coriolis
from ._arm import forward_dynamics as forward_dynamics
from ._arm import gravity as gravity
from ._arm import mass_matrix as mass_matrix
from ._arm import with_payload as with_payload
from ._experiment import Dataset as Dataset
from ._experiment import DataReport as DataReport
from ._experiment import home_command as home_command
from ._experiment import make_dataset as make_dataset
from ._experiment import make_signal as make_signal
from ._experiment import PDServo as PDServo
from ._experiment import PServo as PServo
from ._motor import MotorParams as MotorParams
from ._robot import default_robot as default_robot
from ._robot import deterministic_part as deterministic_part
from ._robot import inverse_dynamics as inverse_dynamics
from ._robot import joint_acceleration as joint_acceleration
from ._robot import Robot as Robot
from ._signals import aprbs as aprbs
from ._signals import chirp as chirp
from ._signals import multisine as multisine
from ._signals import random_steps as random_steps
from ._simulate import simulate as simulate
from ._simulate import Trajectory as Trajectory
from ._uncertainty import CoulombFriction as CoulombFriction
from ._uncertainty import default_uncertainty as default_uncertainty
from ._uncertainty import DisturbanceTorque as DisturbanceTorque
from ._uncertainty import PayloadVariation as PayloadVariation
from ._uncertainty import SumOf as SumOf
from ._uncertainty import Uncertainty as Uncertainty
from ._uncertainty import UserTerm as UserTerm
from ._validate import first_out_of_range as first_out_of_range

# --- model and derivatives: DRN, RTRL, BPTT ---
from ._drn import DRN as DRN
from ._drn import paper_drn as paper_drn
from ._grad import ensemble_loss_and_grad as ensemble_loss_and_grad
from ._grad import jacobian as jacobian
from ._grad import loss_and_grad as loss_and_grad

# --- training, ensembles, metrics, persistence ---
from ._committee import committee_predict as committee_predict
from ._ensemble import EnsembleResult as EnsembleResult
from ._ensemble import fit_ensemble as fit_ensemble
from ._ensemble import init_ensemble as init_ensemble
from ._io import load_model as load_model
from ._io import save_model as save_model
from ._metrics import evaluate as evaluate
from ._metrics import metrics as metrics
from ._train import FitResult as FitResult
from ._train import fit as fit

# --- the training engine: option objects, stop reasons, the problem protocol ---
from ._compile import enable_compile_cache as enable_compile_cache
from ._engine import train as train
from ._engine import TrainOutcome as TrainOutcome
from ._members import EnsembleOutcome as EnsembleOutcome
from ._members import train_ensemble as train_ensemble
from ._options import Checkpoint as Checkpoint
from ._options import LevenbergMarquardt as LevenbergMarquardt
from ._options import Stopping as Stopping
from ._problem import AbstractProblem as AbstractProblem
from ._stop import StopReason as StopReason
from ._train import DRNProblem as DRNProblem

# --- online identification: RTRL sample by sample, payload schedules ---
from ._uncertainty import PayloadSchedule as PayloadSchedule
from ._online import AbstractOnlineRule as AbstractOnlineRule
from ._online import OnlineInfo as OnlineInfo
from ._online import OnlineState as OnlineState
from ._online_guard import Safeguards as Safeguards
from ._online_rules import OnlineGradient as OnlineGradient
from ._online_rules import OnlineRLS as OnlineRLS
from ._online_fit import fit_online as fit_online
from ._online_fit import OnlineResult as OnlineResult

# --- linear baseline: ARX by least squares ---
from ._arx import ARX as ARX
from ._arx import choose_arx as choose_arx
from ._arx import drn_from_arx as drn_from_arx
from ._arx import fit_arx as fit_arx

# --- measured data: records, prediction, residual analysis, identification ---
from ._data import IOData as IOData
from ._data import load_benchmark as load_benchmark
from ._csv import read_csv as read_csv
from ._csv import write_csv as write_csv
from ._predict import predict as predict
from ._predict import prediction_metrics as prediction_metrics
from ._resid import compare as compare
from ._resid import plot_residuals as plot_residuals
from ._resid import residual_analysis as residual_analysis
from ._resid import ResidualAnalysis as ResidualAnalysis
from ._identify import Identification as Identification
from ._identify import identify as identify
from ._identify import normalisation as normalisation
from ._identify import output_bounds as output_bounds
from ._fit_records import fit_records as fit_records
from ._fit_records import RecordsFit as RecordsFit

# --- grey-box identification: physical parameters through the differentiable plant ---
from ._physics import PhysicsProblem as PhysicsProblem
from ._physics import physics_problem as physics_problem
from ._physics_fit import fit_physics as fit_physics
from ._physics_fit import PhysicsFit as PhysicsFit
from ._physics_design import predicted_std as predicted_std
from ._physics_design import sweep_command as sweep_command
from ._hybrid import fit_hybrid as fit_hybrid
from ._hybrid import HybridFit as HybridFit
from ._hybrid import HybridModel as HybridModel
from ._hybrid import HybridProblem as HybridProblem

# importing the hybrid's file format registers it with save_model/load_model
from . import _hybrid_io as _hybrid_io
