"""Simulation: the fabric training rig, pneumatic robots and the Velostat patch model.

Importable without the runtime. Generators yield :class:`Sequence` objects; the sensor
model turns per-taxel surface fields into the raw uint16 frames the ESP32 sends.
"""

from tactoflow.sim.bodies import BODIES, pneunet_body, twist_tube_body, wallet_slab
from tactoflow.sim.closed_form import pure_bend, pure_bend_rigid_beyond, pure_twist
from tactoflow.sim.dataset import DatasetSequence, load_dataset, write_sequence
from tactoflow.sim.press import WalletParams, wallet_sequence
from tactoflow.sim.rod import KirchhoffRod, RodBodyMap, RodParams, RodState, bend_and_twist_deg
from tactoflow.sim.scenes import (
    ROBOTS,
    RobotPreset,
    fabric_canonical_points,
    fabric_rig_sequences,
    fabric_sequence,
    load_robot_mesh,
    robot_sequences,
)
from tactoflow.sim.sensor import (
    ADC_MAX,
    DEFAULT_R_REF_OHM,
    SensorModel,
    SensorParams,
    SensorState,
    adc_to_resistance,
    baseline_r0,
    relative_resistance,
    resistance_to_adc,
)
from tactoflow.sim.sequence import PatchPose, Sequence, actuation_schedule, sample_times, taxel_offsets
from tactoflow.sim.sheet import FabricSheet, SheetParams

__all__ = [
    "BODIES", "DatasetSequence", "SensorState", "WalletParams", "load_dataset", "pneunet_body", "twist_tube_body",
    "wallet_sequence", "wallet_slab", "write_sequence",
    "ADC_MAX", "DEFAULT_R_REF_OHM", "FabricSheet", "KirchhoffRod", "PatchPose", "ROBOTS", "RobotPreset",
    "RodBodyMap", "RodParams", "RodState", "SensorModel", "SensorParams", "Sequence", "SheetParams",
    "actuation_schedule", "adc_to_resistance", "baseline_r0", "bend_and_twist_deg", "fabric_canonical_points",
    "fabric_rig_sequences", "fabric_sequence", "load_robot_mesh", "pure_bend", "pure_bend_rigid_beyond",
    "pure_twist", "relative_resistance", "resistance_to_adc", "robot_sequences", "sample_times", "taxel_offsets",
]
