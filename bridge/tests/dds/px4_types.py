"""px4_msgs types as PX4 1.15/1.16 define them (msg/*.msg), declared for Cyclone DDS /
pycdr2 independently of the Rust codec. Field order and types follow the .msg files."""
import os
from dataclasses import dataclass

if os.environ.get("PX4_TYPES_BACKEND") == "pycdr2":  # golden checks: pycdr2 alone
    from pycdr2 import IdlStruct
    from pycdr2.types import array, float32, float64, int32, int64, uint8, uint16, uint32, uint64
else:  # the Cyclone DDS peer: cyclonedds' own IDL support
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.types import array, float32, float64, int32, int64, uint8, uint16, uint32, uint64

P = "px4_msgs::msg::dds_::"


@dataclass
class ActuatorMotors_(IdlStruct, typename=P + "ActuatorMotors_"):
    timestamp: uint64
    timestamp_sample: uint64
    reversible_flags: uint16
    control: array[float32, 12]


@dataclass
class OffboardControlMode_(IdlStruct, typename=P + "OffboardControlMode_"):
    timestamp: uint64
    position: bool
    velocity: bool
    acceleration: bool
    attitude: bool
    body_rate: bool
    thrust_and_torque: bool
    direct_actuator: bool


@dataclass
class VehicleCommand_(IdlStruct, typename=P + "VehicleCommand_"):
    timestamp: uint64
    param1: float32
    param2: float32
    param3: float32
    param4: float32
    param5: float64
    param6: float64
    param7: float32
    command: uint32
    target_system: uint8
    target_component: uint8
    source_system: uint8
    source_component: uint16
    confirmation: uint8
    from_external: bool


@dataclass
class VehicleCommandAck_(IdlStruct, typename=P + "VehicleCommandAck_"):
    timestamp: uint64
    command: uint32
    result: uint8
    result_param1: uint8
    result_param2: int32
    target_system: uint8
    target_component: uint16
    from_external: bool


@dataclass
class VehicleStatus_(IdlStruct, typename=P + "VehicleStatus_"):
    timestamp: uint64
    armed_time: uint64
    takeoff_time: uint64
    arming_state: uint8
    latest_arming_reason: uint8
    latest_disarming_reason: uint8
    nav_state_timestamp: uint64
    nav_state_user_intention: uint8
    nav_state: uint8
    executor_in_charge: uint8
    valid_nav_states_mask: uint32
    can_set_nav_states_mask: uint32
    failure_detector_status: uint16
    hil_state: uint8
    vehicle_type: uint8
    failsafe: bool
    failsafe_and_user_took_over: bool
    failsafe_defer_state: uint8
    gcs_connection_lost: bool
    gcs_connection_lost_counter: uint8
    high_latency_data_link_lost: bool
    is_vtol: bool
    is_vtol_tailsitter: bool
    in_transition_mode: bool
    in_transition_to_fw: bool
    system_type: uint8
    system_id: uint8
    component_id: uint8
    safety_button_available: bool
    safety_off: bool
    power_input_valid: bool
    usb_connected: bool
    open_drone_id_system_present: bool
    open_drone_id_system_healthy: bool
    parachute_system_present: bool
    parachute_system_healthy: bool
    rc_calibration_in_progress: bool
    calibration_enabled: bool
    pre_flight_checks_pass: bool


@dataclass
class SensorCombined_(IdlStruct, typename=P + "SensorCombined_"):
    timestamp: uint64
    gyro_rad: array[float32, 3]
    gyro_integral_dt: uint32
    accelerometer_timestamp_relative: int32
    accelerometer_m_s2: array[float32, 3]
    accelerometer_integral_dt: uint32
    accelerometer_clipping: uint8
    gyro_clipping: uint8
    accel_calibration_count: uint8
    gyro_calibration_count: uint8


@dataclass
class TimesyncStatus_(IdlStruct, typename=P + "TimesyncStatus_"):
    timestamp: uint64
    source_protocol: uint8
    remote_timestamp: uint64
    observed_offset: int64
    estimated_offset: int64
    round_trip_time: uint32


@dataclass
class VehicleLandDetected_(IdlStruct, typename=P + "VehicleLandDetected_"):
    timestamp: uint64
    freefall: bool
    ground_contact: bool
    maybe_landed: bool
    landed: bool
    in_ground_effect: bool
    in_descend: bool
    has_low_throttle: bool
    vertical_movement: bool
    horizontal_movement: bool
    rotational_movement: bool
    close_to_ground_or_skipped_check: bool
    at_rest: bool


TYPES = {t.__name__[:-1]: t for t in [
    ActuatorMotors_, OffboardControlMode_, VehicleCommand_, VehicleCommandAck_, VehicleStatus_,
    SensorCombined_, TimesyncStatus_, VehicleLandDetected_]}


def build(type_name, fields):
    """An instance from JSON fields (null floats are NaN)."""
    t = TYPES[type_name]
    fix = {k: ([float("nan") if x is None else x for x in v] if isinstance(v, list) else
               (float("nan") if v is None else v)) for k, v in fields.items()}
    return t(**fix)


def to_json(obj):
    out = {}
    for k in type(obj).__dataclass_fields__:
        v = getattr(obj, k)
        if isinstance(v, float) and v != v:
            v = None
        elif isinstance(v, list):
            v = [None if isinstance(x, float) and x != x else x for x in v]
        out[k] = v
    return out
