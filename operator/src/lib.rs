//! teleop-operator: the operator-PC agent.
