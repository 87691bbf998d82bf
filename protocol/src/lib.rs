//! teleop-protocol
