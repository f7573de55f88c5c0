"""Resilience: damage scenarios, and detecting, identifying and recovering from them with the
self-model, one module per stage: scenarios → observe → detect → identify → recover, and
parts (a rigid part attached after a topology change); `experiment` runs them all."""

from vsm_jax.resilience.detect import Calibration as Calibration
from vsm_jax.resilience.detect import DetectConfig as DetectConfig
from vsm_jax.resilience.detect import calibrate as calibrate
from vsm_jax.resilience.detect import detect as detect
from vsm_jax.resilience.detect import model_field as model_field
from vsm_jax.resilience.detect import observation_errors as observation_errors
from vsm_jax.resilience.detect import pose_errors as pose_errors
from vsm_jax.resilience.detect import summary_error as summary_error
from vsm_jax.resilience.experiment import PRESETS as PRESETS
from vsm_jax.resilience.experiment import DamageConfig as DamageConfig
from vsm_jax.resilience.experiment import load_model as load_model
from vsm_jax.resilience.experiment import run_damage as run_damage
from vsm_jax.resilience.identify import DiagnoseConfig as DiagnoseConfig
from vsm_jax.resilience.identify import HypothesisConfig as HypothesisConfig
from vsm_jax.resilience.identify import IdentifyConfig as IdentifyConfig
from vsm_jax.resilience.identify import angle_diff as angle_diff
from vsm_jax.resilience.identify import diagnose as diagnose
from vsm_jax.resilience.identify import fit_stuck_joint as fit_stuck_joint
from vsm_jax.resilience.identify import identify_pose as identify_pose
from vsm_jax.resilience.identify import make_identify as make_identify
from vsm_jax.resilience.observe import Observation as Observation
from vsm_jax.resilience.observe import observe as observe
from vsm_jax.resilience.observe import subsample as subsample
from vsm_jax.resilience.recover import RecoverConfig as RecoverConfig
from vsm_jax.resilience.recover import clamp_joint as clamp_joint
from vsm_jax.resilience.recover import clamp_params as clamp_params
from vsm_jax.resilience.recover import fields_at as fields_at
from vsm_jax.resilience.recover import recover as recover
from vsm_jax.resilience.scenarios import BrokenMotor as BrokenMotor
from vsm_jax.resilience.scenarios import ExtendedLink as ExtendedLink
from vsm_jax.resilience.scenarios import Intact as Intact
from vsm_jax.resilience.scenarios import Scenario as Scenario
from vsm_jax.resilience.scenarios import make_scenario as make_scenario
from vsm_jax.resilience.scenarios import scene_robot as scene_robot
