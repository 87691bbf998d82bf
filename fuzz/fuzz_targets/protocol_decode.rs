//! Fuzz target `protocol_decode`: the wire codec of every message type (docs/CONTRACT.md §5).
//!
//! Properties, for each message type `T`, on arbitrary bytes:
//! - `decode::<T>` and `decode_valid::<T>` never panic;
//! - whatever decodes re-encodes, and `decode(encode(m)) == m` (exact, floats bit for bit up to
//!   `-0.0 == 0.0`); a message that validated still validates after the round trip;
//! - the inbound key and selector parsers (`Keys::operator_of`, `parse_lease_params`) never
//!   panic, and an id they return is one `check_id` accepts.

#![no_main]

use libfuzzer_sys::fuzz_target;
use serde::Serialize;
use serde::de::DeserializeOwned;
use teleop_protocol::ids::check_id;
use teleop_protocol::keys::parse_lease_params;
use teleop_protocol::messages::*;
use teleop_protocol::{CellId, Keys, Validate, decode, decode_valid, encode};

fn round_trip<T>(bytes: &[u8])
where
    T: Serialize + DeserializeOwned + Validate + PartialEq + Clone + std::fmt::Debug,
{
    let valid = decode_valid::<T>(bytes).is_ok();
    let Ok(msg) = decode::<T>(bytes) else {
        assert!(!valid, "decode_valid accepted what decode refused");
        return;
    };
    let again = encode(&msg).expect("a decoded message re-encodes");
    let back: T = decode(&again).expect("an encoded message decodes");
    assert_eq!(back, msg, "decode(encode(m)) != m");
    assert_eq!(
        back.check().is_ok(),
        valid,
        "validity changed across a round trip"
    );
}

fuzz_target!(|data: &[u8]| {
    round_trip::<DeltaCommand>(data);
    round_trip::<JointState>(data);
    round_trip::<Wrench>(data);
    round_trip::<EePose>(data);
    round_trip::<SiteStatus>(data);
    round_trip::<EStop>(data);
    round_trip::<LeaseReply>(data);
    round_trip::<SiteEvent>(data);
    round_trip::<ClockReply>(data);
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(keys) = CellId::new("cell1").map(|c| Keys::new(&c)) {
            if let Some(op) = keys.operator_of(text) {
                assert!(check_id(op.as_str()).is_ok());
            }
        }
        if let Ok((op, _action)) = parse_lease_params(text) {
            assert!(check_id(op.as_str()).is_ok());
        }
    }
});
