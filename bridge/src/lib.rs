//! MAVLink codec of the motor bridge, apart from any transport.
