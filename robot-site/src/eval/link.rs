//! The eval's network and headset models: seeded, deterministic per seed.
//!
//! A [`Profile`] is a one-way delay distribution with loss, used in both directions (operator →
//! site for commands, lease queries, liveliness and clock replies; site → operator for the
//! clock request). Each message draws its own delay, so messages overtake each other as the
//! distribution implies; the pipeline's duplicate and out-of-order rules then act as they do
//! live. [`VrTicks`] is the headset's 90 Hz tick with a small jitter around its nominal times.
//!
//! Owns: the delay, loss and burst draws and the VR tick times.
//! Must never: read a clock or draw from an unseeded source.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A named link profile (`eval --profile`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Profile {
    /// Wired LAN: 1 ms ± 0.2 ms, no loss.
    Lan,
    /// Wide-area link: 50 ms ± 20 ms, no loss.
    Wan,
    /// Lossy Wi-Fi: 5 ms ± 10 ms (floored at 1 ms), bursts of congestion that add ≈ 40 ms and
    /// drop a quarter of the packets; ≈ 2 % loss overall.
    Wifi,
    /// Every message takes exactly this long, ns (the old eval's model; tests).
    Fixed(u64),
}

impl Profile {
    /// `lan`, `wan`, `wifi`, or `fixed-<ms>`.
    pub fn label(&self) -> String {
        match self {
            Profile::Lan => "lan".into(),
            Profile::Wan => "wan".into(),
            Profile::Wifi => "wifi".into(),
            Profile::Fixed(ns) => format!("fixed-{}ms", *ns as f64 * 1e-6),
        }
    }

    /// Parses `lan`, `wan` or `wifi`.
    pub fn parse(s: &str) -> Option<Profile> {
        match s.trim() {
            "lan" => Some(Profile::Lan),
            "wan" => Some(Profile::Wan),
            "wifi" => Some(Profile::Wifi),
            _ => None,
        }
    }

    fn params(&self) -> Params {
        const MS: f64 = 1e6;
        match *self {
            // Our choice: a switched LAN's one-way latency through two hosts' stacks is well
            // under a millisecond to a millisecond; ± is two standard deviations.
            Profile::Lan => Params {
                mean_ns: 1.0 * MS,
                sd_ns: 0.1 * MS,
                floor_ns: 0.3 * MS,
                ..Params::steady()
            },
            // WAN: 50 ± 20 ms one way (± as two standard deviations).
            Profile::Wan => Params {
                mean_ns: 50.0 * MS,
                sd_ns: 10.0 * MS,
                floor_ns: 20.0 * MS,
                ..Params::steady()
            },
            // Lossy Wi-Fi. Our choice: 5 ± 10 ms with a 1 ms floor; a two-state
            // (Gilbert–Elliott) burst model: a burst starts with probability 0.5 % per packet
            // and lasts 10 packets on average (≈ 110 ms at 90 Hz), adds 40 ± 20 ms and drops
            // 25 %; outside bursts 1 % is lost. Steady state: 4.8 % of packets in a burst,
            // ≈ 2.2 % lost overall.
            Profile::Wifi => Params {
                mean_ns: 5.0 * MS,
                sd_ns: 5.0 * MS,
                floor_ns: 1.0 * MS,
                loss: 0.01,
                burst_enter: 0.005,
                burst_leave: 0.1,
                burst_extra_ns: 40.0 * MS,
                burst_sd_ns: 10.0 * MS,
                burst_loss: 0.25,
            },
            Profile::Fixed(ns) => Params {
                mean_ns: ns as f64,
                sd_ns: 0.0,
                floor_ns: ns as f64,
                ..Params::steady()
            },
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Params {
    mean_ns: f64,
    sd_ns: f64,
    floor_ns: f64,
    loss: f64,
    burst_enter: f64,
    burst_leave: f64,
    burst_extra_ns: f64,
    burst_sd_ns: f64,
    burst_loss: f64,
}

impl Params {
    fn steady() -> Self {
        Params {
            mean_ns: 0.0,
            sd_ns: 0.0,
            floor_ns: 0.0,
            loss: 0.0,
            burst_enter: 0.0,
            burst_leave: 1.0,
            burst_extra_ns: 0.0,
            burst_sd_ns: 0.0,
            burst_loss: 0.0,
        }
    }
}

/// One direction of a link: each [`Link::send`] draws that message's fate.
#[derive(Debug, Clone)]
pub struct Link {
    p: Params,
    rng: ChaCha8Rng,
    in_burst: bool,
    /// Messages sent.
    pub sent: u64,
    /// Messages lost.
    pub lost: u64,
}

impl Link {
    /// Direction `stream` (any distinct number per direction) of `profile` for run `seed`.
    pub fn new(profile: Profile, seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6c69_6e6b_0000_0000);
        rng.set_stream(stream);
        Link {
            p: profile.params(),
            rng,
            in_burst: false,
            sent: 0,
            lost: 0,
        }
    }

    /// A message sent at `t_ns`: when it arrives, or `None` if it is lost.
    pub fn send(&mut self, t_ns: u64) -> Option<u64> {
        self.sent += 1;
        let p = self.p;
        let flip = if self.in_burst {
            p.burst_leave
        } else {
            p.burst_enter
        };
        if flip > 0.0 && self.rng.random::<f64>() < flip {
            self.in_burst = !self.in_burst;
        }
        let (loss, extra, extra_sd) = if self.in_burst {
            (p.burst_loss, p.burst_extra_ns, p.burst_sd_ns)
        } else {
            (p.loss, 0.0, 0.0)
        };
        if loss > 0.0 && self.rng.random::<f64>() < loss {
            self.lost += 1;
            return None;
        }
        let mut d = p.mean_ns + extra;
        if p.sd_ns > 0.0 || extra_sd > 0.0 {
            let sd = (p.sd_ns * p.sd_ns + extra_sd * extra_sd).sqrt();
            d += sd * normal(&mut self.rng);
        }
        Some(t_ns + d.max(p.floor_ns) as u64)
    }
}

/// A standard normal draw (Box–Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// VR rate of the synthetic operator, Hz (docs/CONTRACT.md §7).
pub const VR_RATE_HZ: f64 = 90.0;
/// Standard deviation of a VR tick around its nominal time, ns. Our choice: a headset's frame
/// callbacks follow its display's vsync, so the jitter does not accumulate; what reaches the
/// agent wanders by a fraction of a millisecond (the compositor and the browser/Unity loop).
pub const VR_JITTER_SD_NS: f64 = 300_000.0;
/// A tick never strays more than this from its nominal time, ns (keeps ticks in order).
pub const VR_JITTER_MAX_NS: f64 = 1_500_000.0;

/// The headset's ticks: nominal 90 Hz from `t0_ns`, each moved by a seeded jitter.
#[derive(Debug, Clone)]
pub struct VrTicks {
    t0_ns: u64,
    k: u64,
    jitter: bool,
    rng: ChaCha8Rng,
}

impl VrTicks {
    /// Ticks for run `seed` from `t0_ns`; `jitter` off gives the exact 90 Hz grid.
    pub fn new(t0_ns: u64, seed: u64, jitter: bool) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7672_0000_0000_0000);
        rng.set_stream(7);
        VrTicks {
            t0_ns,
            k: 0,
            jitter,
            rng,
        }
    }

    /// The next tick's time, ns.
    pub fn next_tick(&mut self) -> u64 {
        let nominal = self.t0_ns as f64 + self.k as f64 * 1e9 / VR_RATE_HZ;
        self.k += 1;
        let j = if self.jitter {
            (VR_JITTER_SD_NS * normal(&mut self.rng)).clamp(-VR_JITTER_MAX_NS, VR_JITTER_MAX_NS)
        } else {
            0.0
        };
        (nominal + j).max(self.t0_ns as f64) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(profile: Profile, n: u64) -> (f64, f64, f64, u64) {
        let mut l = Link::new(profile, 3, 1);
        let mut d = Vec::new();
        let mut reordered = 0;
        let mut last_arrival = 0;
        for i in 0..n {
            let t = i * 11_111_111;
            if let Some(a) = l.send(t) {
                d.push((a - t) as f64 * 1e-6);
                if a < last_arrival {
                    reordered += 1;
                }
                last_arrival = last_arrival.max(a);
            }
        }
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let sd = (d.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / d.len() as f64).sqrt();
        (mean, sd, l.lost as f64 / n as f64, reordered)
    }

    #[test]
    fn the_profiles_have_their_documented_delay_loss_and_reordering() {
        let (m, sd, loss, re) = stats(Profile::Lan, 20_000);
        assert!((m - 1.0).abs() < 0.05 && sd < 0.15, "lan {m} ± {sd}");
        assert_eq!((loss, re), (0.0, 0), "lan loses and reorders nothing");
        let (m, sd, loss, re) = stats(Profile::Wan, 20_000);
        assert!(
            (m - 50.0).abs() < 1.0 && (sd - 10.0).abs() < 1.0,
            "wan {m} ± {sd}"
        );
        assert_eq!(loss, 0.0);
        assert!(re > 100, "50 ± 20 ms at 90 Hz reorders: {re}");
        let (m, _, loss, re) = stats(Profile::Wifi, 100_000);
        assert!((0.015..0.03).contains(&loss), "wifi loss {loss}");
        assert!(m > 5.0 && m < 10.0, "wifi mean {m}");
        assert!(re > 0);
        // Deterministic per seed, and another seed is another draw.
        let draw = |seed| {
            let mut l = Link::new(Profile::Wifi, seed, 1);
            (0..200).map(|i| l.send(i * 1000)).collect::<Vec<_>>()
        };
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1), draw(2));
    }

    #[test]
    fn vr_ticks_jitter_around_90_hz_and_stay_in_order() {
        let mut v = VrTicks::new(1_000, 5, true);
        let ticks: Vec<u64> = (0..9_000).map(|_| v.next_tick()).collect();
        assert!(ticks.windows(2).all(|w| w[1] > w[0]));
        let span_s = (ticks[8_999] - ticks[0]) as f64 * 1e-9;
        assert!((span_s - 8_999.0 / 90.0).abs() < 0.003, "{span_s}");
        assert!(ticks.iter().enumerate().any(|(k, t)| {
            let nominal = 1_000 + (k as f64 * 1e9 / 90.0) as u64;
            t.abs_diff(nominal) > 100_000
        }));
        let mut exact = VrTicks::new(0, 5, false);
        assert_eq!(exact.next_tick(), 0);
        assert_eq!(exact.next_tick(), 11_111_111);
    }
}
