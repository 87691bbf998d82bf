//! Fuzz target `mxt_decode`: the 196-byte Mxt packet codec (robot-site `melfa::packet`).
//!
//! Properties, on arbitrary bytes:
//! - `decode` never panics; it refuses every length but 196, with the length in the error;
//! - a decoded packet re-encodes to the same bytes except the four reserve words (written as
//!   zero), and `decode(encode(p)) == p`;
//! - every union view (JOINT, POSE, integers, SI conversion) reads any payload without panicking,
//!   and writing a view back reproduces its bytes exactly (f32 bit patterns, NaNs included).
//!
//! The simulator's handling of decoded datagrams is `mxt_sim` (slower: it builds a simulator).

#![no_main]

use libfuzzer_sys::fuzz_target;
use teleop_robot_site::melfa::packet::{
    PACKET_LEN, PAYLOAD_LEN, Packet, PacketError, Payload, decode, encode, offset,
};

const RESERVES: [usize; 4] = [
    offset::RESERVE0,
    offset::RESERVE1,
    offset::RESERVE2,
    offset::RESERVE3,
];

fn views_round_trip(p: &Payload) {
    let j = Payload::from_joint(&p.joint());
    assert_eq!(j.0[..32], p.0[..32], "JOINT view");
    assert_eq!(j.0[32..], [0u8; PAYLOAD_LEN - 32]);
    let i = Payload::from_integers(&p.integers());
    assert_eq!(i.0[..32], p.0[..32], "integer view");
    let pose = p.pose();
    assert_eq!(Payload::from_pose(&pose), *p, "POSE view");
    let _ = pose.to_si();
    let _ = p.joint6_rad();
}

fn check_packet(bytes: &[u8], p: &Packet) {
    let mut buf = [0u8; PACKET_LEN];
    encode(p, &mut buf);
    for (i, (a, b)) in buf.iter().zip(bytes).enumerate() {
        let reserve = RESERVES.iter().any(|r| i == *r || i == *r + 1);
        if reserve {
            assert_eq!(*a, 0, "reserve byte {i} not zero");
        } else {
            assert_eq!(a, b, "byte {i} changed across decode/encode");
        }
    }
    assert_eq!(decode(&buf), Ok(*p), "decode(encode(p)) != p");
    for (_, payload) in p.slots() {
        views_round_trip(payload);
    }
}

fuzz_target!(|data: &[u8]| {
    match decode(data) {
        Ok(p) => check_packet(data, &p),
        Err(PacketError::Length { len }) => {
            assert_ne!(data.len(), PACKET_LEN);
            assert_eq!(len, data.len());
        }
        Err(_) => assert_eq!(data.len(), PACKET_LEN),
    }
});
