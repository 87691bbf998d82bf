//! Fuzz target `mxt_sim`: the controller simulator (robot-site `melfa::sim::SimCore`) fed
//! arbitrary datagrams, as a hostile or broken PC would send them.
//!
//! The input is cut into 196-byte datagrams (a shorter tail is sent as it is), handed to a fresh
//! simulator one controller cycle apart. Properties: the simulator never panics; it answers
//! only datagrams that decode; every reply it sends decodes and re-encodes to itself.

#![no_main]

use libfuzzer_sys::fuzz_target;
use teleop_robot_site::melfa::packet::{PACKET_LEN, decode, encode};
use teleop_robot_site::melfa::sim::{SimConfig, SimCore};

fuzz_target!(|data: &[u8]| {
    let Ok(mut sim) = SimCore::new(SimConfig::default()) else {
        return;
    };
    let cycle_ns = sim.cycle_ns();
    for (k, datagram) in data.chunks(PACKET_LEN).enumerate() {
        let now_ns = 1_000_000_000 + k as u64 * cycle_ns;
        let valid = decode(datagram).is_ok();
        if let Some(reply) = sim.handle(datagram, now_ns) {
            assert!(
                valid,
                "the simulator answered a datagram that does not decode"
            );
            let r = decode(&reply).expect("the simulator's reply decodes");
            let mut again = [0u8; PACKET_LEN];
            encode(&r, &mut again);
            assert_eq!(again, reply, "reply is not in canonical form");
        }
    }
});
