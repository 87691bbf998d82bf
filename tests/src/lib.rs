//! Shared fixtures for the end-to-end tests (see tests/tests/*.rs).
