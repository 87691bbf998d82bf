//! MELFA real-time external control ("Mxt") for the CR800-D: codec, driver thread, simulator.
//!
//! - [`packet`]: the 196-byte packet codec, pure; the only place wire units (mm, f32) are converted.
//!
//! Owns everything that speaks the Mxt wire. Must never run on a tokio task, and its per-cycle
//! path must never allocate, await, block on a lock or log.

pub mod packet;
