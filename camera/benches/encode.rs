//! H.264 encode cost per frame, against baselines measured on the same frames in the same run.
//!
//! For each size (640x480, 1280x720), 300 frames of the moving test pattern at 30 fps and the
//! default 1500 kbps go through, per frame and timed separately: RGB -> I420 (the baseline), the
//! OpenH264 encode of that I420 frame, and the OpenH264 decode of the access unit (a second
//! baseline). It prints p50/p99 of each in ms and the encode/convert and encode/decode ratios,
//! plus the stream's rate and how many decoded frames read back their capture-time code.
//!
//! Run: `cargo bench -p teleop-camera --bench encode`. Whether OpenH264's assembly is in depends
//! on the build (nasm on PATH when openh264-sys2 was built, and `OPENH264_NO_ASM` unset); set
//! `BENCH_LABEL` to name the build in the output.

use std::time::Instant;
use teleop_camera::code;
use teleop_camera::convert;
use teleop_camera::h264::{EncoderSettings, H264Decoder, H264Encoder};
use teleop_camera::pattern::PatternSource;

const FRAMES: u64 = 300;
const FPS: u32 = 30;

fn percentile_ms(samples: &mut [f64], q: f64) -> f64 {
    samples.sort_by(f64::total_cmp);
    let i = ((samples.len() as f64 - 1.0) * q).round() as usize;
    samples[i] * 1e3
}

fn run(width: u32, height: u32) -> Result<(), Box<dyn std::error::Error>> {
    let source = PatternSource::new(width, height)?;
    let mut encoder = H264Encoder::new(EncoderSettings::new(width, height, FPS))?;
    let mut decoder = H264Decoder::new()?;
    let (mut convert_s, mut encode_s, mut decode_s) = (Vec::new(), Vec::new(), Vec::new());
    let (mut bytes, mut codes_ok) = (0usize, 0u64);
    for k in 0..FRAMES {
        let t_ns = 1_765_530_000_000_000_000 + k * 1_000_000_000 / u64::from(FPS);
        let frame = source.frame(t_ns);

        let start = Instant::now();
        let i420 = convert::rgb_to_i420(&frame)?;
        convert_s.push(start.elapsed().as_secs_f64());

        let start = Instant::now();
        let unit = encoder.encode_i420(&i420, false)?;
        encode_s.push(start.elapsed().as_secs_f64());
        bytes += unit.data.len();

        let start = Instant::now();
        let picture = decoder.decode_i420(&unit.data)?;
        decode_s.push(start.elapsed().as_secs_f64());
        if let Some(p) = picture {
            codes_ok +=
                u64::from(code::read_luma(&p.y, width as usize, width, height) == Some(t_ns));
        }
    }
    let (c50, c99) = (
        percentile_ms(&mut convert_s, 0.5),
        percentile_ms(&mut convert_s, 0.99),
    );
    let (e50, e99) = (
        percentile_ms(&mut encode_s, 0.5),
        percentile_ms(&mut encode_s, 0.99),
    );
    let (d50, d99) = (
        percentile_ms(&mut decode_s, 0.5),
        percentile_ms(&mut decode_s, 0.99),
    );
    let kbps = bytes as f64 * 8.0 / (FRAMES as f64 / f64::from(FPS)) / 1000.0;
    println!(
        "{width}x{height}: encode p50 {e50:.3} ms p99 {e99:.3} ms | rgb->i420 p50 {c50:.3} p99 \
         {c99:.3} | decode p50 {d50:.3} p99 {d99:.3} | encode/convert p50 {:.2} p99 {:.2} | \
         encode/decode p50 {:.2} p99 {:.2} | {kbps:.0} kbps | code read back {codes_ok}/{FRAMES}",
        e50 / c50,
        e99 / c99,
        e50 / d50,
        e99 / d99,
    );
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let label = std::env::var("BENCH_LABEL").unwrap_or_else(|_| "unlabelled build".into());
    println!("encode benchmark ({label}), {FRAMES} pattern frames at {FPS} fps, 1500 kbps");
    for (w, h) in [(640, 480), (1280, 720)] {
        run(w, h)?;
    }
    Ok(())
}
