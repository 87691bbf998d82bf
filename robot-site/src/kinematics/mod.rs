//! placeholder, owned by the kinematics work.
