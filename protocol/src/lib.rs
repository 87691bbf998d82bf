//! teleop-protocol: the wire contract between the operator agent, the robot-site agent and any
//! Zenoh tool that watches them (docs/CONTRACT.md §3–§5).
//!
//! This crate owns the message types, the key expressions, the one JSON codec, inbound
//! validation, the pose math both agents share and the NTP-style clock arithmetic. It must never
//! do I/O: no sockets, no files, no async runtime, no Zenoh. Everything else depends on it.
//!
//! - [`camera`]: camera names, the frame attachment, draw reports, the delay stage names.
//! - [`ids`]: validated [`CellId`] / [`OperatorId`] newtypes.
//! - [`keys`]: key-expression builders for every key of docs/CONTRACT.md §4 ([`Keys`]).
//! - [`messages`]: the serde types of docs/CONTRACT.md §5, field names exactly as in the contract.
//! - [`codec`]: [`encode`] / [`decode`] (JSON, bounded to [`MAX_PAYLOAD_BYTES`]).
//! - [`validate`]: [`Validate`] and [`Valid`], the only way to obtain a checked inbound message.
//! - [`pose`]: rotation vectors, `anchor ∘ delta`, `target ⊖ current`, interpolation.
//! - [`report`]: the preflight checklist report both agents' `check` print.
//! - [`time`]: nanosecond time helpers and clock-offset estimation from one exchange.
//!
//! ```
//! use teleop_protocol::{decode_valid, messages::DeltaCommand};
//! let json = br#"{"op":"alice","seq":1,"t_ns":5,"epoch":1,"engaged":true,
//!                "delta":{"p":[0.01,0,0],"r":[0,0,0]}}"#;
//! let cmd = decode_valid::<DeltaCommand>(json).unwrap();
//! assert_eq!(cmd.op, "alice");
//! ```

#![warn(missing_docs)]

pub mod camera;
pub mod codec;
pub mod ids;
pub mod keys;
pub mod messages;
pub mod pose;
pub mod report;
pub mod time;
pub mod validate;

pub use codec::{CodecError, MAX_PAYLOAD_BYTES, decode, decode_valid, encode};
pub use ids::{CellId, IdError, OperatorId};
pub use keys::Keys;
pub use validate::{InboundError, Valid, Validate, ValidationError};
