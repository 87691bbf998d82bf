//! Tests of the kinematics module (see each test's doc for what it checks).
