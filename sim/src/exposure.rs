//! From radiance to 8-bit pixels as a camera makes them: auto-exposure (time, then analog gain
//! when the time is capped), photon shot noise, read noise, sRGB gamma and quantization. Night
//! scenes come out with long exposures, high gain and visible noise, like a real camera.
//!
//! Owns: the sensor model of the RGB and phone cameras. Never: geometry.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::lighting::luminance;

/// Photo-electrons per unit radiance per second of exposure.
const ELECTRONS_PER_RADIANCE_S: f32 = 1.5e6;
/// Full-well capacity, e⁻.
const FULL_WELL: f32 = 15_000.0;
/// Read noise, e⁻ RMS.
const READ_NOISE: f32 = 8.0;
/// Auto-exposure aims the mean at this many electrons (40 % of full well).
const TARGET_ELECTRONS: f32 = 6_000.0;

/// The exposure a camera picked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Exposure time, µs.
    pub time_us: u32,
    /// Analog gain (1 when the time sufficed).
    pub gain: f32,
}

/// Auto-exposure for a scene of `radiance`, with the time limited to `min_us..=max_us`.
pub fn auto_exposure(radiance: &[[f32; 3]], min_us: u32, max_us: u32) -> Exposure {
    let mean = radiance.iter().map(|&r| luminance(r)).sum::<f32>() / radiance.len().max(1) as f32;
    let mean = mean.max(1e-4);
    let wanted_s = TARGET_ELECTRONS / (mean * ELECTRONS_PER_RADIANCE_S);
    let time_s = wanted_s.clamp(min_us as f32 * 1e-6, max_us as f32 * 1e-6);
    Exposure {
        time_us: (time_s * 1e6).round() as u32,
        gain: (wanted_s / time_s).max(1.0),
    }
}

fn srgb(linear: f32) -> f32 {
    if linear <= 0.003_130_8 {
        12.92 * linear
    } else {
        1.055 * linear.powf(1.0 / 2.4) - 0.055
    }
}

/// 8-bit sRGB pixels (RGB interleaved) of `radiance` taken with `exposure`.
pub fn develop(radiance: &[[f32; 3]], exposure: Exposure, rng: &mut impl Rng) -> Vec<u8> {
    let time_s = exposure.time_us as f32 * 1e-6;
    let mut out = Vec::with_capacity(radiance.len() * 3);
    for pixel in radiance {
        for &channel in pixel {
            let electrons = channel.max(0.0) * ELECTRONS_PER_RADIANCE_S * time_s;
            let shot: f32 = StandardNormal.sample(rng);
            let read: f32 = StandardNormal.sample(rng);
            let noisy = electrons + shot * electrons.sqrt() + read * READ_NOISE;
            let value = (noisy * exposure.gain / FULL_WELL).clamp(0.0, 1.0);
            out.push((srgb(value) * 255.0 + 0.5) as u8);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn dark_scenes_get_long_exposure_gain_and_noise() {
        let bright = vec![[0.4f32; 3]; 4096];
        let dark = vec![[0.01f32; 3]; 4096];
        let (eb, ed) = (
            auto_exposure(&bright, 100, 25_000),
            auto_exposure(&dark, 100, 25_000),
        );
        assert!(eb.gain == 1.0 && eb.time_us < 25_000);
        assert!(ed.time_us == 25_000 && ed.gain > 10.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let spread = |pixels: Vec<u8>| {
            let m = pixels.iter().map(|&p| p as f32).sum::<f32>() / pixels.len() as f32;
            (pixels.iter().map(|&p| (p as f32 - m).powi(2)).sum::<f32>() / pixels.len() as f32)
                .sqrt()
        };
        let (sb, sd) = (
            spread(develop(&bright, eb, &mut rng)),
            spread(develop(&dark, ed, &mut rng)),
        );
        assert!(sd > 2.0 * sb, "night noise {sd} vs day {sb}");
    }
}
